"""common/world.py: shipped worlds, and the data folder found by variable with a clear error."""

from __future__ import annotations

import pytest

from swarmslam.common import world as W
from swarmslam.common.studies.experiment import resolve_world


def test_shipped_worlds_load():
    small = W.load_world("small")
    assert small.landmarks.shape == (9, 2) and len(small.waypoints) > 2


def test_missing_data_folder_is_an_error_that_names_the_variable(monkeypatch, tmp_path):
    monkeypatch.setenv(W.DATA_ENV, str(tmp_path / "nowhere"))
    with pytest.raises(FileNotFoundError, match="SWARMSLAM_DATA"):
        W.data_root()
    assert W.data_root(required=False) == tmp_path / "nowhere"


def test_missing_bailey_map_never_falls_back_to_another_world(monkeypatch, tmp_path):
    monkeypatch.setenv(W.DATA_ENV, str(tmp_path))
    with pytest.raises(FileNotFoundError, match="Bailey's map not found"):
        W.bailey_map()
    with pytest.raises(FileNotFoundError, match="SWARMSLAM_DATA"):
        resolve_world(None)  # the experiment's default world


def test_the_variable_points_at_the_data(monkeypatch, tmp_path):
    (tmp_path / "bailey").mkdir()
    (tmp_path / "bailey" / "example_webmap.mat").write_bytes(b"")
    monkeypatch.setenv(W.DATA_ENV, str(tmp_path))
    assert W.bailey_map() == tmp_path / "bailey" / "example_webmap.mat"
    assert resolve_world(None)[0] == str(tmp_path / "bailey" / "example_webmap.mat")
