"""``export --to foxglove``: a recording as an MCAP file of Foxglove's well-known schemas.

Foxglove decodes json, protobuf, flatbuffer, ros1 and cdr channels, not our msgpack ones, so the
export rewrites the run with ``services.monitor.foxglove_bridge`` (the same scene the live
``monitor --foxglove`` serves): protobuf SceneUpdate, PosesInFrame, PoseInFrame and
FrameTransform channels, and JSON channels with a JSON Schema for the Plot panel. The source's
``swarmslam`` metadata is copied, with the source's path under ``exported_from``. Streams: memory
does not grow with the run's length.
"""

from __future__ import annotations

import json
from pathlib import Path

import foxglove
from foxglove.mcap import MCAPWriteOptions

from swarmslam.common.recording import METADATA_NAME
from swarmslam.common.tools.export.feed import ExportResult, feed, prepare_output
from swarmslam.common.tools.export.stream import read_metadata
from swarmslam.services.monitor.foxglove_bridge import FoxgloveBridge
from swarmslam.services.monitor.scene import DRAWN_TOPICS


def export_foxglove(
    source: str | Path, out: str | Path, *, force: bool = False, progress: bool = False
) -> ExportResult:
    """Write ``out`` (an .mcap file) from the recording ``source``; returns what was read and written."""
    source, out = Path(source), Path(out)
    meta = read_metadata(source)
    prepare_output(source, out, force)
    context = foxglove.Context()
    options = MCAPWriteOptions(profile="", compression_threads=0)
    writer = foxglove.open_mcap(out, context=context, writer_options=options)
    try:
        bridge = FoxgloveBridge(context)
        writer.write_metadata(
            METADATA_NAME, {k: json.dumps(v, sort_keys=True) for k, v in {**meta, "exported_from": str(source)}.items()}
        )
        res = feed(source, out, bridge.handle, (*DRAWN_TOPICS, "status"), progress)
    finally:
        writer.close()
    res.files = [out]
    res.figures["foxglove_messages"] = float(bridge.logged)
    return res
