"""Shared fixtures: the read-only data folder ($SWARMSLAM_DATA, else shared/data beside the checkout;
tests that need it are skipped with a message where it is absent)."""

from __future__ import annotations

import dataclasses
import importlib.util
from pathlib import Path
from types import ModuleType

import pytest

from swarmslam.common.config import RunConfig, load_scenario, make_filter_config
from swarmslam.common.world import BAILEY_MAP_FILE, data_root

DATA = data_root(required=False)
BAILEY_MAT = DATA / BAILEY_MAP_FILE
BAILEY_PATH = DATA / "bailey" / "true_path_example_webmap.csv"


@pytest.fixture
def bailey_mat() -> Path:
    if not BAILEY_MAT.exists():
        pytest.skip(f"Bailey's map not found at {BAILEY_MAT} (set SWARMSLAM_DATA to the data folder)")
    return BAILEY_MAT


@pytest.fixture
def small_world() -> str:
    """The shipped small loop world (about 50 x 35 m, 9 landmarks, 1737 steps a lap)."""
    return "small"


def short_config(
    world: Path | str, variant: str = "fastslam1", particles: int = 10, seed: int = 3, loops: int = 1, **kw
) -> RunConfig:
    sc = dataclasses.replace(load_scenario("bailey"), loops=loops)
    return RunConfig(
        run_id="test",
        seed=seed,
        world=str(world),
        scenario=sc,
        filter=make_filter_config(variant, particles=particles, **kw),
    )


def load_benchmark(name: str) -> ModuleType:
    """A script of benchmarks/ (not a package) loaded as a module, e.g. ``load_benchmark("utias_compare")``."""
    path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
