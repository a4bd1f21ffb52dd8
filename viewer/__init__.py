"""The Rerun viewer: :mod:`.sink` logs payloads to a recording stream, :mod:`.view` is
``hqm view`` (files, live bus, ``.rrd``) and the live view ``hqm run`` uses."""
