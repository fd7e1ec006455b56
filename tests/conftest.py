"""Shared fixtures: the read-only data folder ../shared (skipped with a message where absent)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from swarmslam.common.config import RunConfig, load_scenario, make_filter_config

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
BAILEY_MAT = SHARED / "data" / "bailey" / "example_webmap.mat"
BAILEY_PATH = SHARED / "data" / "bailey" / "true_path_example_webmap.csv"


@pytest.fixture
def bailey_mat() -> Path:
    if not BAILEY_MAT.exists():
        pytest.skip(f"Bailey's map not found at {BAILEY_MAT} (../shared/data is not present)")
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
