"""``swarmslam report DIR``: the Markdown report with PNG figures of an experiment folder.

The library function is ``services.report.render_report``; this module only parses and prints.
"""

from __future__ import annotations

import argparse
from typing import Any

from swarmslam.common.studies.report import FIGURES_DIR, GROUPS_CSV, REPORT_NAME, build_report


def register(sub: Any) -> None:
    p = sub.add_parser(
        "report",
        help="render the Markdown report with figures and verdicts of a 'swarmslam experiment' folder",
        description=f"Read the runs stored by 'swarmslam experiment' in DIR and write DIR/{REPORT_NAME} with PNG "
        f"figures in DIR/{FIGURES_DIR}/ as in the paper's section 4 (estimated and true paths with landmarks, pose "
        "error with 2-sigma bounds, R over time, RMSE against particle count, ANEES against time with its chi-square "
        "band), one section per claim of the paper with a table (medians, quartiles, win rate against FastSLAM 1.0 "
        "and Wilcoxon signed-rank p, paired by seed) and the verdict the numbers give (confirmed, not confirmed or "
        f"inconclusive; the rule is stated in the report), and DIR/{GROUPS_CSV} with one row per configuration. "
        "Failed runs are listed and left out.",
    )
    p.add_argument("dir", metavar="DIR", help="the experiment's output folder (swarmslam experiment --out DIR)")
    p.add_argument(
        "--proposed",
        metavar="METHOD",
        help="the method the claims are about (default nf-pso; a method is a variant, with '/corrected' for the "
        "importance-corrected PSO weighting)",
    )
    p.add_argument("--baseline", default="fastslam1", metavar="METHOD", help="the baseline (default fastslam1)")
    p.add_argument(
        "--main-scenario",
        default="paper",
        metavar="NAME",
        help="the scenario of claims (a), (b) and (e) (default paper; the first one present if it is absent)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    rep = build_report(args.dir, proposed=args.proposed, baseline=args.baseline, main_scenario=args.main_scenario)
    print(f"swarmslam report: {rep.path} ({len(rep.figures)} figures)")
    for c in rep.claims:
        print(f"  {c.verdict.label:14s} {c.title}")
        print(f"  {'':14s}   {c.headline}")
    return 0
