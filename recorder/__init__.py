"""zenoh samples -> MCAP.

- :mod:`recorder.writer` -- :class:`~recorder.writer.McapRecorder`, the file layout and the
  chunk/flush policy (what a ``kill -9`` can lose).
- :mod:`recorder.service` -- :class:`~recorder.service.Recorder`, a subscriber drained into
  a writer, with per-key gap/duplicate/reorder/restart detection from the payloads' ``seq``.
- :mod:`recorder.verb` -- ``hqm record``.

Recordings are read back with :func:`replay.reader.open_recording`.
"""
