"""The committed reference recording: reprocessing it must reproduce every output byte for byte.

When a change alters the filter's outputs on purpose, regenerate it (recordings/README.md).
"""

from __future__ import annotations

from pathlib import Path

from swarmslam.services.replay_offline import diff_recordings, load_recording, recorded_config, reprocess

REFERENCE = Path(__file__).resolve().parents[1] / "recordings" / "reference" / "run.mcap"


def test_reference_recording_reprocesses_identically(tmp_path):
    rec = load_recording(REFERENCE)
    assert rec.complete
    cfg = recorded_config(rec)
    assert cfg.world == "small" and cfg.filter.particles == 5
    reprocess(rec, tmp_path, cfg)
    result = diff_recordings(REFERENCE, tmp_path / "run.mcap")
    assert result.identical, result.describe()
