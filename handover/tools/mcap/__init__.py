"""MCAP recordings of the rig: JSON channels with JSON Schemas, readable by Foxglove, PlotJuggler and
the ``mcap`` CLI.

A recording holds one channel per key (topic = the key without its ``handover/<rig>`` prefix,
:func:`shared.keys.topic_for_key`; channel metadata ``key_expr`` and ``message_type``), one JSON
Schema per message type (``handover.<Type>``), camera frames as ``foxglove.RawImage`` or
``foxglove.CompressedImage``, and the metadata records ``handover`` (rig, source), ``run_config``
(:func:`~.reader.read_run_config` loads it back through :func:`shared.config.override`; None for a
recording made before it existed) and ``model_error``. ``log_time`` is the receive time live and
the sim time for ``handover simulate``; ``publish_time`` is the message's sim time. The layout in
full: docs/viewing.md, "What a recording holds".

The writer is chunked (zstd) and flushes the current chunk every ``flush_interval_s`` (and whenever a
chunk is full), so a crash loses at most the messages of the last interval; a file cut short that
way is still read, message by message up to its last whole chunk, by every reader
(:func:`~.reader.check_recording`, :func:`~.reader.recovery_note`).

The modules: :mod:`.schemas` (the JSON Schemas, the message and image JSON codecs, the metadata
names), :mod:`.recorder` (:class:`~.recorder.McapRecorder`, the thread-safe live writer),
:mod:`.writer` (a run's files: :func:`~.writer.write_run`, :func:`~.writer.write_sim_mcap`) and
:mod:`.reader` (:func:`~.reader.iter_recorded`, the metadata readers).
"""
