"""Does a change move any output bit? The reference recording reprocessed under an older revision
and under this one, with every filter variant and both associations, compared message by message.

For changes meant to be pure speed-ups (the reference recording's own test covers only its
recorded configuration, FastSLAM 1.0 with known ids). The older revision is exported as
``swarmslam bench --compare`` does it (``common/studies/bench_compare.py``).

    python3 benchmarks/same_outputs.py --against 714bbef --out /tmp/same

Across a change of the message format, give a recording both revisions read: the older one reads
it as it is, this one through its migration, and the comparison reads the older revision's outputs
through the migration too (``--recording recordings/reference/format1.mcap`` against a format-1
revision).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import warnings
from pathlib import Path

from tqdm import tqdm

from swarmslam.common.studies import bench_compare as C
from swarmslam.common.tools.replay import diff_recordings

REFERENCE = Path(__file__).resolve().parents[1] / "recordings" / "reference" / "run.mcap"
VARIANTS = ("fastslam1", "fastslam2", "pso", "nf-pso", "covmatch")
ASSOCIATIONS = ("known", "ml")


def reprocess(pkgs: Path | None, out: Path, variant: str, association: str, recording: Path = REFERENCE) -> Path:
    """``swarmslam reprocess`` of ``recording`` under an exported revision (``pkgs``) or this one."""
    cmd = (
        [sys.executable, "-m", "swarmslam.common.cli.main"]
        if pkgs is None
        else [sys.executable, "-c", C._CHILD, str(pkgs)]
    )
    args = ["reprocess", str(recording), "--out", str(out), "--variant", variant, "--association", association]
    p = subprocess.run([*cmd, *args], capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(
            f"reprocess {variant}/{association} failed ({'old' if pkgs else 'new'}):\n{p.stderr[-2000:]}"
        )
    return out / "run.mcap"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--against", required=True, help="the older revision (commit, tag or branch)")
    ap.add_argument("--out", required=True, help="scratch folder for the reprocessed recordings")
    ap.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated filter variants")
    ap.add_argument(
        "--recording",
        type=Path,
        default=REFERENCE,
        help="the recording to reprocess (default the reference; across a format change, one both revisions read)",
    )
    args = ap.parse_args()
    pkgs = C.export_revision(C.resolve(args.against))
    cases = [(v, a) for v in args.variants.split(",") for a in ASSOCIATIONS]
    different = 0
    for v, a in tqdm(cases, desc="variants", unit="case"):
        old = reprocess(pkgs, Path(args.out) / "old" / f"{v}-{a}", v, a, args.recording)
        new = reprocess(None, Path(args.out) / "new" / f"{v}-{a}", v, a, args.recording)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the recordings name different revisions, on purpose
            res = diff_recordings(old, new)
        different += not res.identical
        tqdm.write(f"{v:10s} {a:6s} {'identical' if res.identical else 'DIFFERENT: ' + res.describe()}")
    print(f"{len(cases) - different} of {len(cases)} identical")
    return 1 if different else 0


if __name__ == "__main__":
    sys.exit(main())
