"""zenoh samples -> MCAP.

- :mod:`.writer` -- :class:`~hqm_twin.recorder.writer.McapRecorder`, the file layout and
  the chunk/flush policy (what a ``kill -9`` can lose).
- :mod:`.service` -- :class:`~hqm_twin.recorder.service.Recorder`, a subscriber drained
  into a writer, with per-key gap/duplicate/reorder/restart detection from the payloads' ``seq``.
- :mod:`hqm_twin.recorder.verb` -- ``hqm record``.

Recordings are read back with :func:`hqm_twin.replay.reader.open_recording`.
"""
