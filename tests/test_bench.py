"""``swarmslam bench``: the report's structure and the consistency of its numbers.

No timing thresholds: the numbers only have to be positive and agree with each other (real-time
factor = driving time / wall time, per-scan time = wall time / scans). One tiny benchmark (the
shipped small world, one loop, FastSLAM 1.0 with 5 particles, roads of 20 and 60 landmarks) runs
once per module through the command line; the pipeline case runs once over Zenoh.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from swarmslam.common.cli import main as cli
from swarmslam.common.studies import bench as B
from swarmslam.services.sim.step import visible

CASE_KEYS = {"case", "kind", "variant", "particles", "status", "note", "wall_s", "rtf", "scans", "per_scan_ms"}
CASE_KEYS |= {"driving_s", "peak_rss_mb"}


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    path = tmp_path_factory.mktemp("bench") / "bench.json"
    argv = ["bench", "--world", "small", "--loops", "1", "--variants", "fastslam1", "--particles", "5"]
    argv += ["--repeat", "2", "--landmarks", "20,60", "--map-particles", "5", "--skip-pipeline", "--quiet"]
    assert cli.main([*argv, "--json", str(path)]) == 0
    return json.loads(path.read_text())


def check_consistent(c: dict[str, Any]) -> None:
    assert c["status"] == "ok", c["note"]
    assert set(c) >= CASE_KEYS
    assert c["wall_s"] > 0 and c["scans"] > 0 and c["driving_s"] > 0
    assert math.isclose(c["rtf"], c["driving_s"] / c["wall_s"], rel_tol=1e-9)
    assert math.isclose(c["per_scan_ms"], 1e3 * c["wall_s"] / c["scans"], rel_tol=1e-9)


def test_report_structure(report: dict[str, Any]) -> None:
    assert set(report) == {"meta", "cases", "memory_mb", "map_scaling", "targets"}
    meta = report["meta"]
    assert meta["world"] == "small" and meta["scenario"] == "bailey" and meta["repeat"] == 2
    assert meta["cpu_count"] >= 1 and meta["bench_s"] > 0 and "numpy" in meta["versions"]
    assert [c["case"] for c in report["cases"]] == ["sim", "offline/fastslam1/5", "map/20", "map/60"]
    assert report["memory_mb"] == {}  # no pipeline ran
    assert [t["target"] for t in report["targets"]] == [t[0] for t in B.TARGETS]


def test_offline_numbers(report: dict[str, Any]) -> None:
    sim, off = report["cases"][0], report["cases"][1]
    check_consistent(off)
    assert off["peak_rss_mb"] > 0 and off["repeats"] == 2 and len(off["walls_s"]) == 2
    assert off["wall_s"] == min(off["walls_s"]) <= off["wall_median_s"]
    assert off["scans"] == sim["scans"] and off["driving_s"] == sim["driving_s"]
    assert off["steps"] * 0.025 == pytest.approx(off["driving_s"])
    check_consistent(sim)
    assert sim["wall_s"] == off["sim_s"]


def test_map_scaling_numbers(report: dict[str, Any]) -> None:
    small, big = report["cases"][2], report["cases"][3]
    for c, n in ((small, 20), (big, 60)):
        check_consistent(c)
        assert c["landmarks"] == n and c["particles"] == 5
        assert 0 < c["final_map_size"] <= n and 0 < c["mean_map_size"] <= c["final_map_size"]
        assert c["mean_in_view"] > 0 and c["tail_per_scan_ms"] > 0
        assert c["total_s"] >= c["wall_s"]  # the filter's time is part of the whole run's
        assert sum(c["node_s"].values()) == pytest.approx(c["wall_s"])
    assert big["scans"] > 2 * small["scans"]  # the road grows with the landmark count
    s = report["map_scaling"]
    assert s["small"] == 20 and s["large"] == 60
    assert s["ratio"] == pytest.approx(big["per_scan_ms"] / small["per_scan_ms"])
    verdicts = {t["target"]: t for t in report["targets"]}
    assert verdicts["map_scaling"]["measured"] == s["ratio"]
    assert verdicts["map_scaling"]["ratio"] == pytest.approx(s["ratio"] / 2.0)
    assert verdicts["pipeline_wall"]["met"] is None and verdicts["offline_fastslam1_m100"]["measured"] is None


def test_table_prints_every_case(report: dict[str, Any]) -> None:
    text = B.format_report(report)
    for c in report["cases"]:
        assert c["case"] in text
    assert "not run" in text and "target" in text


def test_road_world_keeps_the_density() -> None:
    for n in (35, 1000):
        w = B.road_world(n)
        assert len(w.landmarks) == n and np.all(np.abs(w.landmarks[:, 1]) <= 30.0)
        length = n * math.pi * 30.0 / (4 * B.ROAD_IN_VIEW)  # n / (density x band width)
        assert w.landmarks[:, 0].max() <= length
        assert w.waypoints[-1, 0] == pytest.approx(length - 30.0)
    w = B.road_world(4000)
    xs = np.linspace(200.0, w.waypoints[-1, 0] - 200.0, 40)
    counts = [len(visible(np.array([x, 0.0, 0.0]), w.landmarks, 30.0, 180.0)) for x in xs]
    assert 7.0 < np.mean(counts) < 13.0  # the default density puts 10 in view


def test_skips_and_plan() -> None:
    assert B.offline_plan(["nf-pso", "fastslam1"], [100, 5]) == [
        ("nf-pso", 5),
        ("nf-pso", 100),
        ("fastslam1", 5),
        ("fastslam1", 100),
    ]
    with pytest.raises(ValueError, match="unknown variant"):
        B.offline_plan(["nope"], [5])
    prev = B.Case("offline/fastslam1/1000", "offline", "fastslam1", 1000, status="aborted", note="x")
    assert prev.as_dict()["status"] == "aborted"


def test_the_smoother_runs_once_per_variant_whatever_the_particle_counts() -> None:
    assert B.offline_plan(["fastslam1", "isam2", "batch"], [20, 5]) == [
        ("fastslam1", 5),
        ("fastslam1", 20),
        ("isam2", 0),
        ("batch", 0),
    ]


def test_the_smoothers_offline_cases_give_their_cost_per_scan(tmp_path: Path) -> None:
    """The smoother alone on the small world, one loop: a case per variant, in the table and the JSON."""
    path = tmp_path / "bench.json"
    argv = ["bench", "--world", "small", "--loops", "1", "--variants", "isam2,batch", "--particles", "5"]
    argv += ["--repeat", "1", "--skip-pipeline", "--skip-map-scaling", "--quiet", "--json", str(path)]
    assert cli.main(argv) == 0
    report = json.loads(path.read_text())
    cases = {c["case"]: c for c in report["cases"]}
    assert list(cases) == ["sim", "offline/isam2/0", "offline/batch/0"]
    for v in ("isam2", "batch"):
        c = cases[f"offline/{v}/0"]
        check_consistent(c)
        assert c["variant"] == v and c["particles"] == 0 and c["scans"] == cases["sim"]["scans"]
        assert c["per_scan_ms"] > 0 and c["rmse_position_m"] > 0
    text = B.format_report(report)
    assert "offline/isam2/0" in text and "offline/batch/0" in text


def test_latency_stats_from_arrivals() -> None:
    """Synthetic arrivals: scans every 1 ms all at once (queued), each map 2 ms after the previous."""
    from swarmslam.common import messages

    probe = B.LatencyProbe.__new__(B.LatencyProbe)
    probe.arrivals = {"scan": [], "map": []}
    for k in range(5):
        scan = {"seq": k, "scan": k, "step": 8 * k, "t": 0.2 * k, "ids": np.zeros(0, np.int64), "z": np.zeros((0, 2))}
        probe.arrivals["scan"].append((k * 1_000_000, messages.encode("scan", scan)))
        m = {"seq": k, "scan": k, "step": 8 * k, "t": 0.2 * k, "ids": np.zeros(0, np.int64)}
        m |= {"mean": np.zeros((0, 2)), "cov": np.zeros((0, 2, 2)), "r": np.eye(2), "stats": {}}
        probe.arrivals["map"].append(((2 * k + 2) * 1_000_000, messages.encode("map", m)))
    s = probe.stats()
    assert s["scans_seen"] == s["maps_seen"] == 5
    assert s["latency_max_ms"] == pytest.approx(6.0)  # scan 4 at 4 ms, its map at 10 ms
    assert s["service_p50_ms"] == pytest.approx(2.0) and s["service_p99_ms"] == pytest.approx(2.0)
    assert s["map_interval_p50_ms"] == pytest.approx(2.0)
    assert s["stream_s"] == pytest.approx(0.010)


@pytest.mark.zenoh
def test_pipeline_case(tmp_path: Path) -> None:
    c = B.bench_pipeline("small", particles=5, loops=1, out=tmp_path / "run", timeout=120, progress=False).as_dict()
    check_consistent(c)
    assert c["messages_lost"] == 0 and c["maps_seen"] == c["scans_seen"] == c["scans"]
    assert c["messages_recorded"] > c["scans"] and c["messages_per_s"] > 0
    assert c["latency_p99_ms"] >= c["latency_p50_ms"] > 0 and c["service_p99_ms"] > 0
    assert 0 < c["stream_s"] < c["wall_s"]
    assert c["startup_s"] > 0 and c["shutdown_s"] > 0
    assert c["startup_s"] + c["stream_s"] + c["shutdown_s"] >= c["wall_s"]  # the call encloses the run
    assert {"sim", "pose_filter", "mapper", "evaluator", "recorder"} <= set(c["service_peak_rss_mb"])
    assert all(v > 0 for v in c["service_peak_rss_mb"].values())
    assert (tmp_path / "run" / "run.mcap").exists()
