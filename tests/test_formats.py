"""Older recordings through their migration: the committed format-1 reference (docs/formats.md, "Format versions")."""

from __future__ import annotations

from pathlib import Path

from swarmslam.common.messages import INPUT_TOPICS
from swarmslam.common.recording import FORMAT_VERSION, read_recording, recording_format
from swarmslam.common.tools.replay import diff_recordings, recorded_config, reprocess

REFERENCE = Path(__file__).resolve().parents[1] / "recordings" / "reference"
FORMAT1 = REFERENCE / "format1.mcap"  # the reference run as format 1 recorded it: one message per control step


def test_the_format_1_reference_is_what_it_says() -> None:
    raw = read_recording(FORMAT1, upgrade=False)
    assert recording_format(raw.metadata) == 1 < FORMAT_VERSION
    counts = raw.topics()
    assert counts["control"] == counts["truth"] == counts["pose"] == 1737 and counts["scan"] == 217


def test_a_migrated_recording_has_the_inputs_of_the_same_run_recorded_now() -> None:
    """Format 1's reference, migrated, has the current reference's bytes on every input topic: the
    same simulated run, framed by interval (the current reference was made live, over Zenoh)."""
    old = read_recording(FORMAT1)
    assert old.metadata["format_version"] == FORMAT_VERSION
    counts = old.topics()
    assert counts["control"] == counts["truth"] == counts["pose"] == 218
    result = diff_recordings(FORMAT1, REFERENCE / "run.mcap", INPUT_TOPICS)
    assert result.identical, result.describe()


def test_a_format_1_recording_reprocesses_to_what_the_current_reference_holds(tmp_path: Path) -> None:
    rec = read_recording(FORMAT1)
    reprocess(rec, tmp_path, recorded_config(rec))
    result = diff_recordings(REFERENCE / "run.mcap", tmp_path / "run.mcap")
    assert result.identical, result.describe()
    # The migration of the recorded outputs is exact too: format 1's poses and keyframes, joined and
    # renumbered, are what the current code publishes. (This holds while the filter's outputs are
    # those of the revision that wrote format1.mcap: see recordings/README.md.)
    result = diff_recordings(FORMAT1, tmp_path / "run.mcap")
    assert result.identical, result.describe()


def test_a_partial_read_of_an_older_format_is_migrated_whole() -> None:
    """Reading some topics only (a resume, an export) still frames by interval: the migration needs
    the controls even where they are not asked for."""
    part = read_recording(FORMAT1, topics=("pose", "keyframe/pose_filter"))
    whole = read_recording(FORMAT1)
    assert [m.data for m in part.messages] == [
        m.data for m in whole.messages if m.topic in ("pose", "keyframe/pose_filter")
    ]
