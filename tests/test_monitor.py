"""The Rerun monitor: a short recording converted to .rrd and read back with the Rerun SDK."""

from __future__ import annotations

import dataclasses
import json
import math
import socket
import subprocess
import sys
import time
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rerun.chunk import RrdReader

from swarmslam.common import codec, messages
from swarmslam.common.cli.main import build_parser, main
from swarmslam.common.config import RunConfig, load_scenario, make_filter_config
from swarmslam.common.intervals import STEP_TOPICS, split_steps
from swarmslam.common.recording import RecordingWriter, read_recording
from swarmslam.common.tools.offline import run_offline
from swarmslam.services.monitor import bridge as mb
from swarmslam.services.monitor.node import MonitorNode, convert_recording, schema_topic

# A loop of about 150 m (255 scans) with turns the vehicle can follow (turning radius about 7 m).
WORLD = {
    "landmarks": [
        [10, -8],
        [28, -6],
        [44, 8],
        [42, 30],
        [28, 48],
        [8, 48],
        [-12, 44],
        [-24, 22],
        [-22, 4],
        [6, 20],
        [20, 22],
        [-6, -10],
    ],
    "waypoints": [[20, 0], [35, 10], [35, 30], [20, 40], [0, 40], [-15, 30], [-15, 10], [0, 0]],
}
SERVICES = ("pose_filter", "mapper", "evaluator")

Rows = dict[str, list[tuple[int, float, dict[str, Any]]]]


def _status(
    service: str, state: str, scan: int, rejected: dict[str, int] | None = None, detail: str = ""
) -> dict[str, Any]:
    return {
        "service": service,
        "state": state,
        "scan": scan,
        "detail": detail,
        "counters": {"sent": {}, "received": {}, "lost": {}, "rejected": rejected or {}},
    }


def write_recording(path: Path, cfg: RunConfig, extra: list[tuple[str, dict[str, Any] | bytes]] = ()) -> None:
    """Run the pipeline offline into an MCAP file, with statuses as the live services send them."""
    w = RecordingWriter(path, {"config": cfg.to_dict(), "created_by": "test_monitor"})
    last_t = 0.0
    seqs: Counter[str] = Counter()

    def put(topic: str, msg: dict[str, Any]) -> None:
        nonlocal last_t
        t = messages.sim_time(msg)
        last_t = last_t if t is None else t
        w.write(topic, codec.pack(msg), int(last_t * 1e9), msg["seq"])

    def status(payload: dict[str, Any]) -> None:
        topic = f"status/{payload['service']}"
        put(topic, {"seq": seqs[topic], **payload})
        seqs[topic] += 1

    for svc in SERVICES:
        status(_status(svc, "ready", -1))

    def sink(service: str, topic: str, msg: dict[str, Any]) -> None:
        put(topic, msg)
        if topic == "metrics" and msg["scan"] == 40:  # a mapper status saying it rejected two scans
            status(_status("mapper", "progress", 40, rejected={"scan": 2}))

    run_offline(cfg, sink=sink)
    for svc in SERVICES:
        status(_status(svc, "done", 99))
    for topic, item in extra:
        if isinstance(item, bytes):
            w.write(topic, item, int(last_t * 1e9), 0)
        else:
            status(item)
    w.finish()


def read_rrd(path: Path) -> tuple[Rows, dict[str, dict[str, Any]], set[str]]:
    """Temporal rows per entity as (scan, sim_time s, data), static data per entity, and all timelines."""
    rows: Rows = defaultdict(list)
    static: dict[str, dict[str, Any]] = defaultdict(dict)
    timelines: set[str] = set()
    for chunk in RrdReader(path).stream():
        rb = chunk.to_record_batch()
        data = [f.name for f in rb.schema if (f.metadata or {}).get(b"rerun:kind") == b"data"]
        cols = {name: rb.column(name).to_pylist() for name in data}
        timelines.update(chunk.timeline_names)
        if chunk.is_static:
            for name in data:
                static[chunk.entity_path][name] = cols[name][-1]
            continue
        scans = rb.column("scan").to_pylist()
        times = rb.column("sim_time").cast("int64").to_pylist()
        for i in range(chunk.num_rows):
            rows[chunk.entity_path].append(
                (scans[i], times[i] * 1e-9, {n: cols[n][i] for n in data if cols[n][i] is not None})
            )
    for v in rows.values():
        v.sort(key=lambda r: (r[0], r[1]))
    return rows, static, timelines


def canonical(rows: Rows) -> dict[str, list[str]]:
    """Rows as sorted text, for comparing two conversions by content (not row ids or file bytes)."""
    return {e: sorted(f"{s}|{t!r}|{json.dumps(d, sort_keys=True)}" for s, t, d in v) for e, v in rows.items()}


def path_points(rows: list[tuple[int, float, dict[str, Any]]]) -> np.ndarray:
    """The points of a path logged as segments that each repeat the previous segment's last point."""
    pts: list[list[float]] = []
    for i, (_, _, d) in enumerate(rows):
        seg = d["LineStrips2D:strips"][0]
        pts.extend(seg if i == 0 else seg[1:])
    return np.array(pts, dtype=np.float32)


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A one-loop PSO run with 5 particles on a small world, its recording and decoded messages."""
    tmp = tmp_path_factory.mktemp("monitor")
    world = tmp / "world.json"
    world.write_text(json.dumps(WORLD))
    sc = dataclasses.replace(load_scenario("bailey"), loops=1)
    cfg = RunConfig(
        run_id="monitor-test", seed=2, world=str(world), scenario=sc, filter=make_filter_config("pso", particles=5)
    )
    mcap = tmp / "run.mcap"
    write_recording(mcap, cfg)
    msgs: dict[str, list[dict[str, Any]]] = defaultdict(list)  # control, truth and pose per step
    recorded = read_recording(mcap).messages
    for m in recorded:
        msg = messages.decode(schema_topic(m.topic), m.data)
        msgs[schema_topic(m.topic)].extend(split_steps(m.topic, msg) if m.topic in STEP_TOPICS else [msg])
    t0 = time.monotonic()
    res = convert_recording(mcap, tmp / "a.rrd")
    return {
        "tmp": tmp,
        "mcap": mcap,
        "msgs": msgs,
        "recorded": len(recorded),
        "res": res,
        "rrd": tmp / "a.rrd",
        "read": read_rrd(tmp / "a.rrd"),
        "seconds": time.monotonic() - t0,
    }


def test_conversion_reports_what_it_did(run: dict[str, Any]) -> None:
    res = run["res"]
    assert res.rrd == run["rrd"] and res.rrd.stat().st_size > 0
    assert res.messages == run["recorded"]
    assert (res.rejected, res.draw_failures, res.complete) == (0, 0, True)


def test_entities_and_row_counts_on_the_scan_timeline(run: dict[str, Any]) -> None:
    rows, static, timelines = run["read"]
    msgs = run["msgs"]
    particles, maps, metrics = msgs["particles"], msgs["map"], msgs["metrics"]
    scans = len(msgs["scan"])
    assert scans == len(particles) == len(maps) == len(metrics) > 50
    assert timelines == {"scan", "sim_time"}, "data must not carry the wall-clock log_time timeline"
    last_scan_step = msgs["scan"][-1]["step"]
    tail = int(msgs["truth"][-1]["step"] > last_scan_step)
    expected = {
        mb.PARTICLES: len(particles),
        mb.SCAN_RAYS: scans,
        mb.TRUE_PATH: scans + tail,
        mb.EST_PATH: scans + tail,
        mb.TRUE_VEHICLE: scans + tail,
        mb.EST_VEHICLE: scans + tail,
        "plots/position_error/mean": len(metrics),
        "plots/position_error/best": len(metrics),
        "plots/position_error/bound_2sigma": len(metrics),
        "plots/heading_error/mean": len(metrics),
        "plots/heading_error/bound_2sigma": len(metrics),
        "plots/neff/neff": len(particles),
        "plots/neff/resampled": sum(p["resampled"] for p in particles),
        "plots/pso/iterations": sum("pso_iterations" in p["stats"] for p in particles),
        "plots/pso_fitness/after": sum("fitness_after" in p["stats"] for p in particles),
        "plots/r_range/estimate": len(maps),
        "plots/r_bearing/truth": len(maps),
        "plots/nees/log10": sum(m.get("nees") is not None for m in metrics),
        "plots/map_rmse/rmse": sum(m.get("map_rmse") is not None for m in metrics),
        mb.SUMMARY: 1,
    }
    seen = Counter(int(i) for m in maps for i in m["ids"])
    expected.update({f"{mb.EST_LANDMARKS}/{i}": n for i, n in seen.items()})
    got = {e: len(rows.get("/" + e, [])) for e in expected}
    assert got == expected
    assert expected["plots/pso/iterations"] == sum(p["stats"]["reobserved"] > 0 for p in particles) > 0
    for e in (mb.MAP, mb.TRUE_LANDMARKS, mb.WAYPOINTS, mb.CONFIG, *mb.SERIES):
        assert "/" + e in static, e


def test_logged_positions_equal_the_recording(run: dict[str, Any]) -> None:
    rows, static, _ = run["read"]
    msgs = run["msgs"]
    f32 = np.float32
    world = msgs["world"][0]
    landmarks = np.array(static["/" + mb.TRUE_LANDMARKS]["Points2D:positions"], f32)
    assert np.array_equal(landmarks, world["landmarks"].astype(f32))
    got = rows["/" + mb.PARTICLES]
    assert [s for s, _, _ in got] == [p["scan"] for p in msgs["particles"]]
    for (_, t, d), p in zip(got, msgs["particles"], strict=True):
        assert np.array_equal(np.array(d["Points2D:positions"], f32), p["poses"][:, :2].astype(f32))
        assert len(d["Points2D:colors"]) == len(p["poses"])
        assert t == pytest.approx(p["t"], abs=1e-9)
    truth = np.vstack([world["start_pose"][:2], [m["pose"][:2] for m in msgs["truth"]]]).astype(f32)
    assert np.array_equal(path_points(rows["/" + mb.TRUE_PATH]), truth)
    est = np.vstack([world["start_pose"][:2], [m["mean"][:2] for m in msgs["pose"]]]).astype(f32)
    assert np.array_equal(path_points(rows["/" + mb.EST_PATH]), est)
    last_mean: dict[int, np.ndarray] = {}
    for m in msgs["map"]:
        last_mean.update({int(i): mu for i, mu in zip(m["ids"], m["mean"], strict=True)})
    for i, mu in last_mean.items():
        d = rows[f"/{mb.EST_LANDMARKS}/{i}"][-1][2]
        assert np.array_equal(np.array(d["Points2D:positions"][0], f32), mu.astype(f32))
        outline = np.array(d["LineStrips2D:strips"][0])
        assert outline.shape == (mb.ELLIPSE_POINTS, 2)
        assert np.allclose(outline.mean(axis=0), mu, atol=1e-3 + 0.05 * np.ptp(outline))
    pose_at = {m["step"]: m["mean"] for m in msgs["pose"]}
    for (_, _, d), scan in zip(rows["/" + mb.SCAN_RAYS], msgs["scan"], strict=True):
        x, y, th = pose_at[scan["step"]]
        ends = np.array([[x + r * math.cos(th + b), y + r * math.sin(th + b)] for r, b in scan["z"]]).reshape(-1, 2)
        rays = np.array(d.get("LineStrips2D:strips", []), dtype=np.float64).reshape(-1, 2, 2)
        assert np.allclose(rays[:, 1], ends, atol=1e-4) and np.allclose(rays[:, 0], [x, y], atol=1e-4)


def test_time_series_values(run: dict[str, Any]) -> None:
    rows, _, _ = run["read"]
    msgs = run["msgs"]
    metrics = msgs["metrics"]
    values = [d["Scalars:scalars"][0] for _, _, d in rows["/plots/position_error/mean"]]
    assert values == [m["pos_err"] for m in metrics]
    heading = [d["Scalars:scalars"][0] for _, _, d in rows["/plots/heading_error/mean"]]
    assert heading == [m["head_err_deg"] for m in metrics]
    cov_at = {m["step"]: m["cov"] for m in msgs["pose"]}
    bound = [d["Scalars:scalars"][0] for _, _, d in rows["/plots/position_error/bound_2sigma"]]
    assert bound == pytest.approx([2 * math.sqrt(cov_at[m["step"]][0, 0] + cov_at[m["step"]][1, 1]) for m in metrics])
    neff = [d["Scalars:scalars"][0] for _, _, d in rows["/plots/neff/neff"]]
    assert neff == [p["neff"] for p in msgs["particles"]]
    r_true = msgs["world"][0]["r_true"]
    truth = [d["Scalars:scalars"][0] for _, _, d in rows["/plots/r_bearing/truth"]]
    assert truth == pytest.approx([math.degrees(math.sqrt(r_true[1, 1]))] * len(msgs["map"]))
    nees = [d["Scalars:scalars"][0] for _, _, d in rows["/plots/nees/log10"]]
    assert nees == pytest.approx([math.log10(m["nees"]) for m in metrics if m.get("nees") is not None])


def test_event_log(run: dict[str, Any]) -> None:
    rows, _, _ = run["read"]
    events = [(d["TextLog:level"][0], d["TextLog:text"][0]) for _, _, d in rows["/" + mb.EVENTS]]
    texts = [t for _, t in events]
    assert sum(t.startswith("pose_filter: resampled at scan") for t in texts) == sum(
        p["resampled"] for p in run["msgs"]["particles"]
    )
    for svc in SERVICES:
        assert ("INFO", f"{svc}: ready") in events and ("INFO", f"{svc}: done") in events
    assert ("WARN", "mapper: 2 message(s) rejected on scan (2 in all)") in events
    assert not any("progress" in t for t in texts), "progress statuses are not events"
    assert any(t.startswith("evaluator: summary: rmse_position_m") for t in texts)
    assert any(t.startswith("sim: end of the run") for t in texts)


def test_two_conversions_give_the_same_data(run: dict[str, Any]) -> None:
    again = run["tmp"] / "b.rrd"
    live_like = run["tmp"] / "c.rrd"
    convert_recording(run["mcap"], again)
    convert_recording(run["mcap"], live_like, batch_series=False)  # one log call per value, as live
    first = canonical(run["read"][0])
    assert canonical(read_rrd(again)[0]) == first
    assert canonical(read_rrd(live_like)[0]) == first


def test_rejected_messages_and_failures_reach_the_event_log(tmp_path: Path, run: dict[str, Any]) -> None:
    rec = read_recording(run["mcap"])
    bad = tmp_path / "bad.mcap"
    w = RecordingWriter(bad, rec.metadata)
    for m in rec.messages:
        if m.topic in ("world", "status/mapper"):
            w.write(m.topic, m.data, m.log_time, m.sequence)
    w.write("scan", b"\xc1 not msgpack", 0, 0)
    failed = _status("sim", "failed", 3, detail="service lost: ['mapper']")
    w.write("status/sim", codec.pack({"seq": 0, **failed}), 0, 0)
    w.finish()
    res = convert_recording(bad, tmp_path / "bad.rrd")
    assert (res.rejected, res.draw_failures) == (1, 0)
    rows = read_rrd(tmp_path / "bad.rrd")[0]["/" + mb.EVENTS]
    events = [(d["TextLog:level"][0], d["TextLog:text"][0]) for _, _, d in rows]
    rejected = "monitor: rejected a message on scan: not valid msgpack"
    assert any(lv == "WARN" and t.startswith(rejected) for lv, t in events)
    assert ("ERROR", "sim: failed (service lost: ['mapper'])") in events


def test_monitor_node_protocol() -> None:
    class Exploding:
        def __init__(self) -> None:
            self.seen: list[str] = []

        def handle(self, topic: str, msg: dict[str, Any]) -> None:
            self.seen.append(topic)
            raise RuntimeError("drawing bug")

    bridge = Exploding()
    node = MonitorNode(bridge)  # type: ignore[arg-type]
    assert node.name == "monitor" and node.outputs == ()
    assert set(node.inputs) == {t for t in messages.SCHEMAS if t != "status"} | {"status/*"}
    assert node.handle("pose", {"seq": 0}) == [] and not node.finished
    assert node.handle("summary", {"seq": 0, "summary": {}}) == [] and node.finished
    assert node.failures == 2 and bridge.seen == ["pose", "summary"]


def test_cli_converts_headless_and_explains_missing_sinks(
    run: dict[str, Any], monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    out = run["tmp"] / "cli.rrd"
    assert main(["monitor", "--from", str(run["mcap"]), "--save", str(out), "--quiet"]) == 0
    assert f"open it with: rerun {out}" in capsys.readouterr().out
    assert len(read_rrd(out)[0]["/" + mb.PARTICLES]) == len(run["msgs"]["particles"])
    assert main(["monitor", "--from", str(run["mcap"]), "--viewer"]) == 1
    assert "no display here: use --save FILE.rrd" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["monitor", "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for opt in ("--from", "--save", "--viewer", "--connect-viewer", "--run", "--connect", "--listen", "rerun FILE.rrd"):
        assert opt in text


def test_geometry_helpers() -> None:
    cov = np.array([[[4.0, 0.0], [0.0, 1.0]]])
    outline = mb.covariance_ellipses(np.array([[1.0, 2.0]]), cov, sigma=2.0, n=5)
    assert np.allclose(np.sort(np.abs(outline[0] - [1.0, 2.0]).max(axis=0)), [2.0, 4.0])
    rays = mb.scan_rays(np.array([1.0, 1.0, math.pi / 2]), np.array([[2.0, 0.0], [1.0, -math.pi / 2]]))
    assert np.allclose(rays, [[[1, 1], [1, 3]], [[1, 1], [2, 1]]])
    rgb = mb.weight_colours(np.log(np.array([0.5, 0.5e-3, 1e-9])))
    assert tuple(rgb[0]) == (253, 231, 37) and tuple(rgb[1]) == tuple(rgb[2]) == (68, 1, 84)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.zenoh
def test_live_monitor_over_zenoh(tmp_path: Path, run: dict[str, Any]) -> None:
    from swarmslam.common.bus import Bus

    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    out = tmp_path / "live.rrd"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "swarmslam.common.cli.main",
            "monitor",
            "--run",
            "livetest",
            "--listen",
            endpoint,
            "--save",
            str(out),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    bus = Bus("livetest", "tester", connect=[endpoint])
    try:
        up = {"monitor": False}
        bus.watch_alive(lambda name, alive: up.__setitem__(name, alive))
        deadline = time.monotonic() + 30
        while not up.get("monitor") and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
        assert up.get("monitor"), "the monitor did not come up"
        topics = ("world", "particles", "summary")
        bus.probe(topics, {"monitor": topics}, timeout=30, live=True)  # its subscriptions have reached us
        msgs = run["msgs"]
        for topic in ("world", "particles", "summary"):
            for m in msgs[topic][:3]:
                bus.publish(topic, messages.encode(topic, m))
        code = proc.wait(timeout=30)
    finally:
        bus.close()
        if proc.poll() is None:
            proc.kill()
    assert code == 0, proc.stdout.read().decode() if proc.stdout else ""
    rows, static, _ = read_rrd(out)
    assert len(rows["/" + mb.PARTICLES]) == 3 and "/" + mb.TRUE_LANDMARKS in static


def test_unknown_association_is_drawn_with_its_statistics(tmp_path: Path) -> None:
    """An ml run: the best particle's landmarks as one entity, and the association counts as series."""
    sc = dataclasses.replace(load_scenario("bailey-clutter"), loops=1)
    fc = make_filter_config("fastslam1", particles=10, association="ml")
    cfg = RunConfig(run_id="monitor-ml", seed=2, world="small", scenario=sc, filter=fc)
    mcap = tmp_path / "ml.mcap"
    write_recording(mcap, cfg)
    res = convert_recording(mcap, tmp_path / "ml.rrd")
    assert not res.rejected
    rows, _, _ = read_rrd(tmp_path / "ml.rrd")
    assert len(rows["/map/estimated_near_best"]) == 217
    new = [d["Scalars:scalars"][0] for _, _, d in rows["/plots/association/new"]]
    assert sum(new) >= 9  # every true landmark was created once, and clutter besides
    assert rows["/plots/association/reobserved"]


def test_rays_start_at_the_mounted_sensor_and_turn_with_its_yaw(tmp_path: Path) -> None:
    """A sensor 3 m ahead and 0.5 m left of the pose, turned 20° left: the Rerun view's and the
    Foxglove scene's rays start at the sensor and leave it at the heading plus the yaw plus the
    bearing (before, the Rerun view drew them from the pose and neither turned them)."""
    from swarmslam.services.monitor.scene import RaysItem, SceneFollower

    world = tmp_path / "world.json"
    world.write_text(json.dumps(WORLD))
    sc = dataclasses.replace(load_scenario("bailey"), loops=1, sensor_ahead=3.0, sensor_left=0.5, sensor_yaw_deg=20.0)
    cfg = RunConfig(
        run_id="monitor-mount",
        seed=1,
        world=str(world),
        scenario=sc,
        filter=make_filter_config("fastslam1", particles=5),
    )
    mcap = tmp_path / "mount.mcap"
    write_recording(mcap, cfg)
    decoded = [
        (schema_topic(m.topic), messages.decode(schema_topic(m.topic), m.data)) for m in read_recording(mcap).messages
    ]
    pose_at = {p["step"]: p["mean"] for t, m in decoded if t == "pose" for p in split_steps(t, m)}
    scans = [m for t, m in decoded if t == "scan" and len(m["z"])]

    def expected(scan: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        x, y, th = pose_at[scan["step"]]
        sx, sy = x + 3.0 * math.cos(th) - 0.5 * math.sin(th), y + 3.0 * math.sin(th) + 0.5 * math.cos(th)
        a = th + math.radians(20.0) + scan["z"][:, 1]
        ends = np.stack([sx + scan["z"][:, 0] * np.cos(a), sy + scan["z"][:, 0] * np.sin(a)], axis=1)
        return np.array([sx, sy]), ends

    convert_recording(mcap, tmp_path / "mount.rrd")
    rows, _, _ = read_rrd(tmp_path / "mount.rrd")
    drawn = {s: d for s, _, d in rows["/" + mb.SCAN_RAYS]}
    assert len(scans) > 100
    for scan in scans:
        start, ends = expected(scan)
        rays = np.array(drawn[scan["scan"]]["LineStrips2D:strips"], dtype=np.float64).reshape(-1, 2, 2)
        assert np.allclose(rays[:, 0], start, atol=1e-3) and np.allclose(rays[:, 1], ends, atol=1e-3)

    follower = SceneFollower()
    follower.configure(read_recording(mcap, topics=()).metadata)
    items = [item for t, m in decoded for item in follower.feed(t, m) if isinstance(item, RaysItem)]
    by_scan = {item.scan: item for item in items}
    for scan in scans:
        start, ends = expected(scan)
        assert np.allclose(by_scan[scan["scan"]].rays[:, 0], start) and np.allclose(
            by_scan[scan["scan"]].rays[:, 1], ends
        )
