"""The committed reference recording: reprocessing it must reproduce every output byte for byte.

When a change alters the filter's outputs on purpose, regenerate it (recordings/README.md).
"""

from __future__ import annotations

from pathlib import Path

from swarmslam.common.messages import INPUT_TOPICS
from swarmslam.common.tools.replay import (
    diff_recordings,
    load_recording,
    record_offline_run,
    recorded_config,
    reprocess,
)

REFERENCE = Path(__file__).resolve().parents[1] / "recordings" / "reference" / "run.mcap"


def test_reference_recording_reprocesses_identically(tmp_path):
    rec = load_recording(REFERENCE)
    assert rec.complete
    cfg = recorded_config(rec)
    assert cfg.world == "small" and cfg.filter.particles == 5
    reprocess(rec, tmp_path, cfg)
    result = diff_recordings(REFERENCE, tmp_path / "run.mcap")
    assert result.identical, result.describe()


def test_simulator_streams_reproduce_the_references_inputs(tmp_path):
    """The simulator's noise streams are pinned too: simulated again from the recorded configuration,
    world, controls, truth and scans equal the reference's byte for byte (the test above reads them
    from the file, so it would not notice a change to them)."""
    cfg = recorded_config(load_recording(REFERENCE, topics=("world",)))
    record_offline_run(cfg, tmp_path)
    result = diff_recordings(REFERENCE, tmp_path / "run.mcap", INPUT_TOPICS)
    assert result.identical, result.describe()
