"""``swarmslam bench --compare REV``: the revision is exported and imported as its own package, the
options pass through, and the ratio table pairs the cases both ran."""

from __future__ import annotations

import subprocess
import sys

import pytest

from swarmslam.common.studies import bench_compare as C


def test_an_unknown_revision_is_a_clear_error():
    with pytest.raises(ValueError, match="not a revision of the git checkout"):
        C.resolve("no-such-revision-anywhere")


def test_the_exported_revision_is_what_the_child_imports(tmp_path):
    commit = C.resolve("HEAD")
    pkgs = C.export_revision(commit, cache=tmp_path)
    assert (pkgs / "swarmslam" / "common" / "cli" / "main.py").is_file()
    assert C.export_revision(commit, cache=tmp_path) == pkgs  # exported once
    code = "import sys; sys.path.insert(0, sys.argv[1]); import swarmslam.common as c; print(c.__file__)"
    out = subprocess.run([sys.executable, "-c", code, str(pkgs)], capture_output=True, text=True, check=True)
    assert out.stdout.strip().startswith(str(tmp_path)), out.stdout
    help_text = subprocess.run(
        [sys.executable, "-c", C._CHILD, str(pkgs), "bench", "--help"], capture_output=True, text=True, check=True
    ).stdout
    assert "--skip-pipeline" in help_text
    # what the bench child starts (the pipeline's services, as python -m) imports the revision too
    grandchild = "import subprocess, sys; subprocess.run([sys.executable, '-c', 'import swarmslam.common as c; print(c.__file__)'])"
    out = subprocess.run(
        [sys.executable, "-c", grandchild], capture_output=True, text=True, check=True, env=C.child_env(pkgs)
    )
    assert out.stdout.strip().startswith(str(tmp_path)), out.stdout


def test_bench_options_pass_through_without_compare_and_json():
    argv = ["--quick", "--compare", "abc", "--json", "x.json", "--particles", "5,10", "--compare=def", "--json=y"]
    assert C.bench_argv(argv) == ["--quick", "--particles", "5,10"]


def test_the_table_pairs_cases_and_gives_new_over_old():
    def case(name, wall, status="ok", kind="offline"):
        return {"case": name, "status": status, "kind": kind, "wall_s": wall, "per_scan_ms": wall, "peak_rss_mb": 100}

    old = {"cases": [case("a", 2.0), case("b", 1.0), case("c", 1.0, "failed")]}
    new = {"cases": [case("a", 1.0), case("c", 1.0), case("d", 1.0)]}
    table = C.compare_table(old, new, "old", "new")
    rows = [line.split() for line in table.splitlines()[2:]]
    assert [r[:2] for r in rows] == [["a", "wall_s"], ["a", "per_scan_ms"], ["a", "peak_rss_mb"]]
    assert rows[0][-1] == "0.50" and rows[2][-1] == "1.00"
