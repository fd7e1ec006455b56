"""Offline replay: reprocess reproduces a recording byte for byte, diff
names the first difference, damaged recordings are salvaged up to their last complete chunk.

One short run (a 10-landmark square world, Bailey's noise, one loop, 5 particles) is recorded
once per module; every test reads it or a copy.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk

from swarmslam.common import codec, messages
from swarmslam.common import recording as recording_module
from swarmslam.common.cli import main as cli
from swarmslam.common.cli.options import add_run_options, config_from_args
from swarmslam.common.config import RunConfig, load_scenario, make_filter_config
from swarmslam.common.recording import (
    FORMAT_VERSION,
    FormatError,
    NotMcapError,
    RecordedMessage,
    Recording,
    RecordingWriter,
)
from swarmslam.common.tools.replay import (
    RECORDING_NAME,
    SUMMARY_NAME,
    SalvageWarning,
    VersionWarning,
    channel_infos,
    diff_recordings,
    first_field_difference,
    load_recording,
    provenance,
    record_offline_run,
    recorded_config,
    reprocess,
    write_offline_recording,
)
from tests.waiting import wait_until

FORMAT1 = Path(__file__).resolve().parents[1] / "recordings" / "reference" / "format1.mcap"
WORLD = {
    "landmarks": [[10, -8], [30, -8], [50, 8], [50, 32], [30, 48], [10, 48], [-8, 30], [-8, 10], [20, 20], [30, 25]],
    "waypoints": [[0, 0], [40, 0], [40, 40], [0, 40]],
}


@pytest.fixture(scope="module")
def cfg(tmp_path_factory: pytest.TempPathFactory) -> RunConfig:
    world = tmp_path_factory.mktemp("world") / "square.json"
    world.write_text(json.dumps(WORLD))
    return RunConfig(
        run_id="replay-test",
        seed=3,
        world=str(world),
        scenario=load_scenario("bailey", loops=1),
        filter=make_filter_config("fastslam1", particles=5),
    )


@pytest.fixture(scope="module")
def recorded(cfg: RunConfig, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return record_offline_run(cfg, tmp_path_factory.mktemp("original"))


def _chunk_layout(path: Path) -> tuple[list[int], list[int]]:
    """End offset and message count of every chunk, from the file's own summary section."""
    with open(path, "rb") as f:
        index = make_reader(f).get_summary().chunk_indexes
    ends = sorted(ci.chunk_start_offset + ci.chunk_length for ci in index)
    with open(path, "rb") as f:
        counts = [
            sum(isinstance(r, Message) for r in breakup_chunk(c))
            for c in StreamReader(f, emit_chunks=True).records
            if isinstance(c, Chunk)
        ]
    return ends, counts


def test_reprocess_reproduces_every_output_byte_for_byte(recorded: Path, cfg: RunConfig, tmp_path: Path) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # same versions, complete file: nothing to warn about
        summary = reprocess(recorded, tmp_path)
    new = tmp_path / RECORDING_NAME
    result = diff_recordings(recorded, new)
    assert result.identical, result.describe()
    # the outputs and the state keyframes (map_final exists with unknown association only)
    assert set(result.channels) == set(messages.RECOMPUTED_TOPICS) - {"map_final", *messages.SMOOTHER_TOPICS}
    assert all(c.count_a > 0 for c in result.channels.values())
    assert diff_recordings(recorded, new, messages.INPUT_TOPICS).identical
    original = load_recording(recorded)
    [final] = original.by_topic("summary")
    evaluator = codec.unpack(final.data)["summary"]
    assert {k: summary[k] for k in evaluator} == evaluator
    assert summary["inputs_complete"] and summary["mode"] == "reprocess"
    assert json.loads((tmp_path / SUMMARY_NAME).read_text())["rmse_position_m"] == evaluator["rmse_position_m"]
    assert recorded_config(load_recording(new)) == cfg
    figures_only = reprocess(recorded, tmp_path / "figures", record=False)
    assert not (tmp_path / "figures" / RECORDING_NAME).exists() and figures_only["recording"] is None
    assert {k: figures_only[k] for k in evaluator} == evaluator


def test_changed_parameter_reports_first_difference(recorded: Path, cfg: RunConfig, tmp_path: Path) -> None:
    more = dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter, particles=8))
    reprocess(recorded, tmp_path, more)
    result = diff_recordings(recorded, tmp_path / RECORDING_NAME)
    assert not result.identical
    first = result.first
    assert first is not None
    # The first output in file order is the first scan's map prior, for 5 particles against 8.
    assert (first.topic, first.index, first.sequence_a, first.reason) == ("map_prior", 0, 0, "bytes differ")
    assert first.field is not None and first.field.path == "mean"  # M x K x 2: 5 vs 8 particles
    # The first interval's estimates: means over a different particle set, from the first step on.
    pose = result.channels["pose"].first
    assert pose is not None and pose.index == 0 and pose.field is not None
    assert pose.field.path == "mean" and pose.field.index == (0, 0) and pose.field.a != pose.field.b
    assert all(c.count_a == c.count_b for c in result.channels.values())
    assert "first difference: map_prior message 0 (seq 0" in result.describe()


def test_first_field_difference_walks_maps_lists_and_array_bits() -> None:
    a = {"seq": 1, "stats": {"n": 2, "x": 0.0}, "v": np.arange(6.0).reshape(2, 3), "l": [1, 2]}
    assert first_field_difference(a, dict(a)) is None
    d = first_field_difference(a, {**a, "stats": {"n": 2, "x": -0.0}})
    assert d is not None and d.path == "stats.x"  # equal as floats, different bits
    b = a["v"].copy()
    b[1, 2] = 7.0
    d = first_field_difference(a, {**a, "v": b})
    assert d is not None and (d.path, d.index, d.a, d.b) == ("v", (1, 2), 5.0, 7.0)
    d = first_field_difference(a, {**a, "v": np.zeros((3, 2))})
    assert d is not None and d.detail == "shapes differ"
    d = first_field_difference(a, {**a, "v": a["v"].astype(np.int64)})
    assert d is not None and d.detail == "dtypes differ"
    d = first_field_difference(a, {**a, "seq": 1.0})
    assert d is not None and d.path == "seq" and "type" in d.detail
    d = first_field_difference(a, {k: v for k, v in a.items() if k != "l"})
    assert d is not None and d.path == "l" and d.detail == "missing in B"
    d = first_field_difference(a, {**a, "l": [1, 2, 3]})
    assert d is not None and d.detail == "list lengths differ"


def test_diff_counts_missing_messages(recorded: Path) -> None:
    full = load_recording(recorded)
    last_pose = max(i for i, m in enumerate(full.messages) if m.topic == "pose")
    fewer = Recording(full.path, full.metadata, [m for i, m in enumerate(full.messages) if i != last_pose])
    result = diff_recordings(full, fewer)
    ch = result.channels["pose"]
    assert (ch.count_a - ch.count_b, ch.differing) == (1, 0)
    assert ch.first is not None and ch.first.reason == "missing in B" and ch.first.index == ch.count_b
    assert [t for t, c in result.channels.items() if not c.identical] == ["pose"]
    with pytest.raises(ValueError, match="neither"):
        diff_recordings(full, fewer, ["no_such_topic"])


def test_truncated_recording_is_salvaged_up_to_its_last_complete_chunk(recorded: Path, tmp_path: Path) -> None:
    data = recorded.read_bytes()
    full = load_recording(recorded)
    ends, counts = _chunk_layout(recorded)
    assert len(ends) >= 3 and sum(counts) == len(full.messages)
    cuts = [9, 100, ends[0] - 1, ends[0], ends[0] + 1, ends[1] + 7, len(data) // 2, ends[-1], len(data) - 1]
    cut_file = tmp_path / "cut.mcap"
    for cut in cuts:
        cut_file.write_bytes(data[:cut])
        with pytest.warns(SalvageWarning, match=r"salvaged \d+ messages from the first \d+ of \d+ bytes"):
            rec = load_recording(cut_file)
        expected = sum(n for n, end in zip(counts, ends, strict=True) if end <= cut)
        assert not rec.complete
        assert len(rec.messages) == expected, cut
        assert [m.data for m in rec.messages] == [m.data for m in full.messages[:expected]]
        assert rec.salvaged_bytes <= cut and rec.total_bytes == cut
        assert rec.metadata == full.metadata or cut < 200


def test_reprocessing_a_truncated_recording_gives_a_prefix_of_the_outputs(recorded: Path, tmp_path: Path) -> None:
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(recorded.read_bytes()[: recorded.stat().st_size // 2])
    with pytest.warns(SalvageWarning) as caught:
        summary = reprocess(cut, tmp_path / "out")
    assert any("inputs end at step" in str(w.message) for w in caught)
    assert not summary["inputs_complete"] and "rmse_position_m" not in summary
    full, new = load_recording(recorded), load_recording(tmp_path / "out" / RECORDING_NAME)
    for topic in (t for t in messages.OUTPUT_TOPICS if t != "map_final"):
        a, b = [m.data for m in full.by_topic(topic)], [m.data for m in new.by_topic(topic)]
        assert len(b) < len(a) and a[: len(b)] == b, topic
    assert len(new.by_topic("particles")) > 0


KILLED_WRITER = """
import sys, time
from swarmslam.common import codec, messages
from swarmslam.common.config import RunConfig
from swarmslam.common.recording import RecordingWriter
from swarmslam.common.tools.offline import sim_source
import json
cfg = RunConfig.from_dict(json.loads(sys.argv[2]))
w = RecordingWriter(sys.argv[1], {"config": cfg.to_dict()}, flush_interval=0.02)
for _, topic, msg in sim_source(cfg):
    w.write(topic, codec.pack(msg), int(round((messages.sim_time(msg) or 0.0) * 1e9)), msg["seq"])
    time.sleep(0.005)
"""


def test_sigkilled_writer_leaves_a_salvageable_file(cfg: RunConfig, tmp_path: Path) -> None:
    from swarmslam.common.tools.offline import sim_source

    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", KILLED_WRITER, str(path), cfg.to_json()])

    def written() -> bool:
        assert proc.poll() is None, "the writer ended before it could be killed"
        return path.exists() and path.stat().st_size >= 30_000

    try:
        wait_until(written, 120, "30 kB written")  # however loaded the machine
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    with pytest.warns(SalvageWarning, match="salvaged"):
        rec = load_recording(path)
    assert not rec.complete and len(rec.messages) > 100
    expected = [codec.pack(msg) for _, _, msg in sim_source(cfg)][: len(rec.messages)]
    assert [m.data for m in rec.messages] == expected  # a prefix, in order
    assert all(c.gaps == 0 for c in channel_infos(rec).values())


def test_not_mcap_gets_a_clear_error(recorded: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    text = tmp_path / "notes.mcap"
    text.write_text("these are not the bytes you are looking for\n")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(NotMcapError, match="not an MCAP file"):
        load_recording(text)
    with pytest.raises(NotMcapError, match="empty"):
        load_recording(empty)
    with pytest.raises(NotMcapError):
        reprocess(text, tmp_path / "out")
    with pytest.raises(NotMcapError):
        diff_recordings(recorded, text)
    for argv in (["info", str(text)], ["diff", str(recorded), str(empty)], ["reprocess", str(text), "--out", "x"]):
        assert cli.main(argv) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and ("MCAP" in err[0] or "empty" in err[0]), err


def test_info_prints_topics_counts_and_configuration(recorded: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["info", str(recorded)]) == 0
    out = capsys.readouterr().out
    counts = load_recording(recorded).topics()
    for topic, n in counts.items():
        assert any(line.split()[:2] == [topic, str(n)] for line in out.splitlines()), topic
    assert "status      complete" in out and "fastslam1" in out and "numpy" in out
    assert "duration" in out and "s of sim time" in out


def test_info_reports_salvage(recorded: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(recorded.read_bytes()[:-5])
    assert cli.main(["info", str(cut)]) == 0
    assert "truncated or damaged: salvaged" in capsys.readouterr().out


def test_cli_reprocess_and_diff(recorded: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    same, other = tmp_path / "same", tmp_path / "other"
    assert cli.main(["reprocess", str(recorded), "--out", str(same), "--check", "--progress"]) == 0
    assert "identical" in capsys.readouterr().out
    assert cli.main(["diff", str(recorded), str(same / RECORDING_NAME)]) == 0
    assert cli.main(["diff", str(recorded), str(same / RECORDING_NAME), "--all-topics"]) == 0
    capsys.readouterr()
    assert cli.main(["reprocess", str(recorded), "--out", str(other), "--particles", "8"]) == 0
    assert json.loads((other / SUMMARY_NAME).read_text())["particles"] == 8
    capsys.readouterr()
    assert cli.main(["diff", str(recorded), str(other / RECORDING_NAME), "--topics", "particles"]) == 1
    out = capsys.readouterr().out
    assert "first difference: particles message 0 (seq 0" in out
    assert "first differing field poses: (5, 3) != (8, 3) (shapes differ)" in out
    assert cli.main(["reprocess", str(recorded), "--out", str(other), "--loops", "3"]) == 1
    assert "cannot change them" in capsys.readouterr().err


def test_other_versions_warn_that_bytes_may_differ(recorded: Path, cfg: RunConfig, tmp_path: Path) -> None:
    original = load_recording(recorded)
    versions = {**original.metadata["versions"], "numpy": "0.0.1"}
    old = tmp_path / "old.mcap"
    pairs = [(m.topic, codec.unpack(m.data)) for m in original.messages]
    write_offline_recording(old, cfg, pairs, metadata={"versions": versions})
    everything = list(original.topics())
    assert diff_recordings(recorded, old, everything).identical  # the same messages, re-encoded
    with pytest.warns(VersionWarning, match=r"numpy 0\.0\.1 \(recorded\).*bytes may differ"):
        reprocess(old, tmp_path / "out")


def test_provenance_is_enough_to_replay(cfg: RunConfig, recorded: Path) -> None:
    p = provenance(cfg)
    assert set(p) >= {"config", "versions", "git_revision", "created_by"}
    assert {"numpy", "msgpack", "mcap", "swarmslam", "python"} <= set(p["versions"])
    assert isinstance(p["git_revision"], str) and p["git_revision"]
    assert RunConfig.from_dict(json.loads(json.dumps(p))["config"]) == cfg  # survives the JSON metadata
    meta = load_recording(recorded).metadata
    assert RunConfig.from_dict(meta["config"]) == cfg and meta["versions"] == p["versions"]


def test_config_from_args_takes_a_base(cfg: RunConfig) -> None:
    p = argparse.ArgumentParser()
    add_run_options(p)
    assert config_from_args(p.parse_args([])) == RunConfig()  # unchanged without a base
    assert config_from_args(p.parse_args([]), base=cfg) == cfg
    varied = config_from_args(p.parse_args(["--particles", "8", "--seed", "4"]), base=cfg)
    assert (varied.filter.particles, varied.seed) == (8, 4)
    assert dataclasses.replace(varied, seed=cfg.seed, filter=cfg.filter) == cfg
    stat = config_from_args(p.parse_args(["--variant", "nf-pso", "--r-statistic", "innovation"]), base=cfg)
    assert (stat.filter.variant, stat.filter.r_statistic) == ("nf-pso", "innovation")
    assert config_from_args(p.parse_args(["--particles", "8"]), base=stat).filter.r_statistic == "innovation"


def test_a_run_option_keeps_every_filter_field_it_does_not_name(cfg: RunConfig) -> None:
    # a recording's configuration (an importer's, say) may set any filter field: reprocessing it
    # with --particles or --variant must change only what the option names
    p = argparse.ArgumentParser()
    add_run_options(p)
    f = cfg.filter
    changed = {
        "window": f.window + 7,
        "r_floor_sigma": 0.123,
        "resample_fraction": 0.25,
        "association_hold_drift": not f.association_hold_drift,
        "evidence_range_m": 30.0,
        "association_drift": 0.02,
    }
    base = dataclasses.replace(cfg, filter=dataclasses.replace(f, **changed))
    for argv in (["--particles", "8"], ["--variant", "fastslam2"], ["--association", "ml"]):
        fc = config_from_args(p.parse_args(argv), base=base).filter
        assert {k: getattr(fc, k) for k in changed} == changed, argv


def test_every_option_has_help() -> None:
    parser = cli.build_parser()
    [sub] = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    for name in ("reprocess", "diff", "info"):
        cmd = sub.choices[name]
        assert cmd.description
        for action in cmd._actions:
            assert action.help, f"{name} {action.dest} has no help"


def test_channel_infos_count_sequence_gaps() -> None:
    msgs = [RecordedMessage("scan", s, 10 * s, b"") for s in (0, 1, 3, 4)] + [RecordedMessage("end", 0, 50, b"")]
    infos = channel_infos(Recording(Path("x.mcap"), {}, msgs))
    assert (infos["scan"].count, infos["scan"].gaps, infos["scan"].last_ns) == (4, 1, 40)
    assert infos["end"].gaps == 0


def test_diff_tells_last_bit_float_differences_from_real_ones():
    from swarmslam.common import codec
    from swarmslam.common.recording import RecordedMessage
    from swarmslam.common.tools.replay import LAST_BITS_ULPS, _last_bits, max_ulps

    x = 0.1 + 0.2
    near = float(np.nextafter(x, 1.0))
    assert max_ulps({"a": x, "b": [1, 2]}, {"a": near, "b": [1, 2]}) == 1.0
    assert max_ulps(np.array([1.0, -0.0]), np.array([1.0, 0.0])) == 0.0  # -0.0 and 0.0: equal values
    assert max_ulps({"a": 1}, {"a": 2}) is None  # an integer differs: a real change
    assert max_ulps({"a": x}, {"b": x}) is None
    assert max_ulps(np.array([np.nan]), np.array([1.0])) is None
    far = x * (1 + 1e-9)

    def msg(v: float) -> RecordedMessage:
        return RecordedMessage("metrics", 0, 0, codec.pack({"v": np.array([v, 2.0])}))

    assert _last_bits(msg(x), msg(near))
    assert not _last_bits(msg(x), msg(far))
    assert max_ulps(x, far) > LAST_BITS_ULPS


def _rewrite_format(src: Path, dst: Path, version: int | None) -> None:
    """A copy of ``src``, bytes unchanged, whose metadata names ``version`` (None: no format_version at all)."""
    rec = load_recording(src, upgrade=False)
    meta = {**rec.metadata, "format_version": version}
    w = RecordingWriter(dst, meta)
    for m in rec.messages:
        w.write(m.topic, m.data, m.log_time, m.sequence)
    w.finish()


def test_recordings_carry_their_format_version(recorded: Path, tmp_path: Path, capsys) -> None:
    """New recordings name the format; an unversioned one reads as format 1 and reprocesses; a newer
    one is refused saying which version and what to do; a missing migration is refused too."""
    rec = load_recording(recorded)
    assert rec.metadata["format_version"] == FORMAT_VERSION == 2
    old = tmp_path / "unversioned.mcap"  # format 1's streams, without the field, as it began
    _rewrite_format(FORMAT1, old, None)
    assert cli.main(["info", str(old)]) == 0
    assert "format      1 (unversioned" in capsys.readouterr().out
    s = reprocess(old, tmp_path / "re", record=False)
    assert s["inputs_complete"]
    newer = tmp_path / "newer.mcap"
    _rewrite_format(recorded, newer, FORMAT_VERSION + 1)
    with pytest.raises(FormatError, match=f"message format {FORMAT_VERSION + 1}, newer than this swarmslam"):
        reprocess(newer, tmp_path / "re2")
    assert cli.main(["reprocess", str(newer), "--out", str(tmp_path / "re3")]) != 0
    assert "upgrade swarmslam" in capsys.readouterr().err
    assert cli.main(["info", str(newer)]) == 0  # info reads any version, and says which
    assert f"format      {FORMAT_VERSION + 1} (this swarmslam reads {FORMAT_VERSION})" in capsys.readouterr().out


def test_an_older_format_goes_through_its_migration(recorded: Path, tmp_path: Path, monkeypatch) -> None:
    calls = []

    def to_next(rec: Recording) -> Recording:
        calls.append(len(rec.messages))
        return rec

    monkeypatch.setattr(recording_module, "FORMAT_VERSION", 3)
    monkeypatch.setattr(recording_module, "MIGRATIONS", {2: to_next})
    two, one = tmp_path / "v2.mcap", tmp_path / "v1.mcap"
    _rewrite_format(recorded, two, 2)
    _rewrite_format(recorded, one, 1)
    rec = recording_module.read_recording(two)
    assert calls and rec.metadata["format_version"] == 3
    with pytest.raises(FormatError, match="has no migration from 1"):
        recording_module.read_recording(one)
