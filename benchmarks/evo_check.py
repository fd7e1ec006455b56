"""evo against our own figure: APE after a rigid path fit, on TUM exports of reference runs.

evo (GPL-3.0) is never imported nor a dependency: this script installs it into a throwaway venv
under /tmp (``--venv``, reused when it is there already; pip reaches the package index), exports
each run with ``swarmslam export --to tum`` and runs ``evo_ape tum true.txt est.txt -a`` on it,
with HOME pointed at a temporary folder so that evo's settings file lands there too. Our figure is
``common.tools.export.tum.path_fit_rmse``: the RMS position error after the rigid 2-D fit (rotation
and shift, no scale) of the estimated path onto the true path, what evo's ``-a`` (SE(3) Umeyama,
no scale) computes on planar paths. The two must agree within ``--tolerance`` (relative, 1 %).

Runs: the committed reference recording (``recordings/reference/run.mcap``, the ``small`` world),
an offline run on Bailey's map (2 loops, 100 particles, seed 1), and UTIAS MRCLAM Dataset 6 robot 2
imported (``--utias-duration`` seconds) and reprocessed with its recorded configuration; the last
two are skipped, with a note, when the data folder lacks them. Exit 1 on any disagreement.
Example (the table in docs/results/interop.md)::

    nice -n 10 python3 benchmarks/evo_check.py
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

from swarmslam.common.config import RunConfig, load_scenario, make_filter_config
from swarmslam.common.tools.export.tum import EST_NAME, TRUE_NAME, export_tum, path_fit_rmse, read_tum
from swarmslam.common.tools.importers.utias import import_utias
from swarmslam.common.tools.replay import record_offline_run, reprocess
from swarmslam.common.world import data_root

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "recordings" / "reference" / "run.mcap"
DATA = data_root(required=False)
EVO_VERSION = "1.38.1"  # the version this check was last run with; --evo-version changes it


def ensure_evo(venv: Path, version: str) -> Path:
    """``evo_ape`` in the throwaway venv, installing evo there first if needed."""
    exe = venv / "bin" / "evo_ape"
    if not exe.is_file():
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
        subprocess.run([str(venv / "bin" / "pip"), "install", "-q", f"evo=={version}"], check=True)
    return exe


def evo_ape_rmse(exe: Path, folder: Path, home: Path) -> float:
    """The ``rmse`` line of ``evo_ape tum true.txt est.txt -a`` run in ``folder``."""
    env = dict(os.environ, HOME=str(home), MPLBACKEND="Agg")
    out = subprocess.run(
        [str(exe), "tum", TRUE_NAME, EST_NAME, "-a"], cwd=folder, env=env, capture_output=True, text=True, check=True
    ).stdout
    m = re.search(r"^\s*rmse\s+([0-9.eE+-]+)\s*$", out, re.M)
    if m is None:
        raise RuntimeError(f"no rmse in evo_ape's output:\n{out}")
    return float(m.group(1))


def runs(work: Path, utias_duration: float) -> list[tuple[str, Path]]:
    """(name, recording) of each reference run available here."""
    out = [("reference (small world, 5 particles)", REFERENCE)]
    bailey = DATA / "bailey" / "example_webmap.mat"
    if bailey.is_file():
        cfg = RunConfig(
            run_id="evo-bailey",
            seed=1,
            world=str(bailey),
            scenario=load_scenario("bailey"),
            filter=make_filter_config("fastslam1", particles=100),
        )
        out.append(("Bailey's map, 2 loops, 100 particles", record_offline_run(cfg, work / "bailey")))
    else:
        print(f"note: {bailey} is absent: skipping the Bailey run")
    utias = DATA / "utias" / "MRCLAM_Dataset6"
    if utias.is_dir():
        imported = work / "utias" / "robot2.mcap"
        import_utias(utias, 2, imported, duration=utias_duration)
        reprocess(imported, work / "utias" / "re")
        out.append((f"MRCLAM 6 robot 2, {utias_duration:.0f} s, 100 particles", work / "utias" / "re" / "run.mcap"))
    else:
        print(f"note: {utias} is absent: skipping the UTIAS run")
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--venv", type=Path, default=Path("/tmp/swarmslam-evo-venv"), help="the throwaway venv for evo")
    p.add_argument("--evo-version", default=EVO_VERSION, help=f"evo version to install (default {EVO_VERSION})")
    p.add_argument("--tolerance", type=float, default=0.01, help="relative agreement required (default 0.01)")
    p.add_argument("--utias-duration", type=float, default=600.0, help="seconds of the UTIAS run (default 600)")
    args = p.parse_args()
    exe = ensure_evo(args.venv, args.evo_version)
    bad = 0
    with tempfile.TemporaryDirectory(prefix="swarmslam-evo-") as tmp:
        work = Path(tmp)
        print("| run | poses | RMS plain (m) | ours after path fit (m) | evo_ape -a (m) | relative difference |")
        print("|---|---:|---:|---:|---:|---:|")
        for i, (name, rec) in enumerate(runs(work, args.utias_duration)):
            folder = work / f"tum{i}"
            export_tum(rec, folder)
            est, true = read_tum(folder / EST_NAME), read_tum(folder / TRUE_NAME)
            ours = path_fit_rmse(est[:, 1:3], true[:, 1:3])
            theirs = evo_ape_rmse(exe, folder, work)
            rel = abs(theirs - ours["path_fit_rmse_m"]) / max(ours["path_fit_rmse_m"], 1e-12)
            bad += rel > args.tolerance
            print(
                f"| {name} | {len(est)} | {ours['rmse_position_m']:.4f} | {ours['path_fit_rmse_m']:.6f} "
                f"| {theirs:.6f} | {rel:.2e} |"
            )
    print("agree" if not bad else f"{bad} run(s) disagree by more than {args.tolerance:.0%}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
