"""Options shared by the commands that run a filter, and their translation into a RunConfig."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from swarmslam.common.config import DEFAULT_KEYFRAME_EVERY, VARIANTS, RunConfig, load_scenario
from swarmslam.common.topology import SMOOTHER_VARIANTS
from swarmslam.services.smoother.variants import filter_config


def rate_type(text: str) -> float:
    """'max' (as fast as the services allow: 0) or a positive real-time factor."""
    if text == "max":
        return 0.0
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--rate takes 'max' or a positive number, not {text!r}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError("--rate must be positive (or 'max')")
    return v


GATE_OFF = "off"


def gate_type(text: str) -> float | str:
    """'off' or a probability in (0, 1) for the chi-square measurement gate."""
    if text == GATE_OFF:
        return GATE_OFF
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--gate takes a probability such as 0.999, or 'off', not {text!r}") from None
    if not 0.0 < v < 1.0:
        raise argparse.ArgumentTypeError("--gate must be a probability strictly between 0 and 1 (or 'off')")
    return v


def add_run_options(p: argparse.ArgumentParser) -> None:
    """The options every filter-running command accepts (run, the single services, replay, reprocess)."""
    g = p.add_argument_group("run configuration")
    g.add_argument(
        "--config", metavar="FILE", help="a run configuration JSON (e.g. from a recording); options below override it"
    )
    g.add_argument(
        "--world",
        metavar="FILE",
        help="world: Bailey's .mat, a JSON with landmarks/waypoints, or 'default' (the project's own)",
    )
    g.add_argument(
        "--scenario",
        metavar="NAME",
        help="noise and sensor preset (see 'swarmslam scenarios') or a preset .json file; default bailey",
    )
    g.add_argument(
        "--variant",
        choices=[*sorted(VARIANTS), *SMOOTHER_VARIANTS],
        help="named filter variant; default fastslam1; isam2 and batch run the factor-graph smoother alone (no pose "
        "filter or mapper), scored online (isam2) or smoothed by batch Levenberg-Marquardt (batch)",
    )
    g.add_argument("--particles", type=int, metavar="M", help="number of particles; default 100")
    g.add_argument("--sampler", choices=["prior", "pso", "fastslam2"], help="pose sampler (overrides the variant's)")
    g.add_argument(
        "--weighting",
        choices=["paper", "corrected"],
        help="PSO weighting rule: the paper's likelihood, or the importance-corrected one",
    )
    g.add_argument(
        "--swarms",
        type=int,
        metavar="K",
        help="number of PSO sub-swarms (1 = the paper's single swarm); under the paper rule each needs 2 or more particles",
    )
    g.add_argument("--pso-max-iter", type=int, metavar="N", help="PSO iteration cap per scan")
    g.add_argument(
        "--pso-threshold",
        type=float,
        metavar="Q",
        help="PSO stops when the best fitness is below the chi-square quantile Q (e.g. 0.99)",
    )
    g.add_argument(
        "--adapt-r",
        choices=["static", "anfis", "covmatch"],
        help="measurement covariance R: fixed, ANFIS-adapted, or covariance matching",
    )
    g.add_argument(
        "--r-statistic",
        choices=["paired", "innovation"],
        help="what the R adaptation matches (anfis, covmatch): 'paired' differences of a landmark's "
        "innovations, which cancel map and pose error (default), or the paper's raw 'innovation's; "
        "on the MRCLAM data persistent range errors cancel in the pairs and R falls to its floor",
    )
    g.add_argument(
        "--gate",
        type=gate_type,
        metavar="P|off",
        help="chi-square gate on each measurement's innovation at probability P (e.g. 0.999): outliers are "
        "neither fused nor fully weighted; 'off' fuses everything (the default unless the recording says otherwise)",
    )
    g.add_argument(
        "--association",
        choices=["known", "ml"],
        help="data association: 'known' uses the source's landmark ids (the default where it has them), 'ml' "
        "lets each particle associate by maximum likelihood with mutual exclusion, new landmarks below p0 and "
        "removal by negative evidence, ignoring the ids (docs/usage.md, 'Unknown data association')",
    )
    g.add_argument(
        "--known-map",
        action="store_true",
        default=None,
        help="seed the mapper with the true landmarks (localisation only)",
    )
    g.add_argument(
        "--seed", type=int, metavar="S", help="random seed; the simulator's noise depends on it alone; default 1"
    )
    g.add_argument("--loops", type=int, metavar="L", help="laps of the waypoint loop; default 2")
    g.add_argument(
        "--keyframe-every",
        type=int,
        metavar="K",
        help="pose filter and mapper publish their state every K scans, for --resume; 0 = never; "
        f"default {DEFAULT_KEYFRAME_EVERY}",
    )
    g.add_argument(
        "--run",
        dest="run_id",
        metavar="ID",
        help="run id: names the run's Zenoh key space swarmslam/<ID>/ and its folder",
    )


VARIANT_FIELDS = ("variant", "sampler", "adapt_r")
"""The filter fields a named variant sets (``config.make_filter_config``); a run option keeps the others."""


def config_from_args(args: argparse.Namespace, base: RunConfig | None = None) -> RunConfig:
    """Build the RunConfig from a base and the explicit options on top.

    The base is --config if given, else ``base`` (e.g. a recording's configuration, so that
    reprocess and replay vary only what the user names), else the defaults.
    """
    if getattr(args, "config", None):
        base = RunConfig.from_dict(json.loads(Path(args.config).read_text()))
    elif base is None:
        base = RunConfig()
    sc = base.scenario
    if args.scenario:
        sc = load_scenario(args.scenario)
    if args.loops is not None:
        sc = dataclasses.replace(sc, loops=args.loops)
    fc = base.filter
    gate = getattr(args, "gate", None)
    overrides = {
        "particles": args.particles,
        "sampler": args.sampler,
        "weighting": args.weighting,
        "swarms": args.swarms,
        "pso_max_iter": args.pso_max_iter,
        "pso_threshold_quantile": args.pso_threshold,
        "adapt_r": args.adapt_r,
        "r_statistic": getattr(args, "r_statistic", None),
        "known_map": args.known_map,
        "gate_probability": gate if isinstance(gate, float) else None,
        "association": getattr(args, "association", None),
    }
    if args.variant or any(v is not None for v in overrides.values()):
        # every field of the base but those a variant defines: the options change only what they name
        keep = {f.name: getattr(fc, f.name) for f in dataclasses.fields(fc) if f.name not in VARIANT_FIELDS}
        variant = args.variant or fc.variant
        if not args.variant:  # keep the base's sampler and R rule unless a new variant is named
            keep.update(sampler=fc.sampler, adapt_r=fc.adapt_r)
        keep.update({k: v for k, v in overrides.items() if v is not None})
        fc = filter_config(variant, **keep)
    if gate == GATE_OFF:
        fc = dataclasses.replace(fc, gate_probability=None)
    keyframe_every = getattr(args, "keyframe_every", None)
    return RunConfig(
        run_id=args.run_id or base.run_id,
        seed=base.seed if args.seed is None else args.seed,
        world=args.world or base.world,
        scenario=sc,
        filter=fc,
        keyframe_every=base.keyframe_every if keyframe_every is None else keyframe_every,
    )


@contextmanager
def warnings_to_stderr(command: str) -> Iterator[None]:
    """Print the warnings raised inside as one line each, ``swarmslam CMD: warning: ...``.

    Warnings such as a salvaged recording or differing package versions are for the user, not
    a traceback-style ``file:line: UserWarning`` report.
    """
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            yield
        finally:
            for w in caught:
                print(f"swarmslam {command}: warning: {w.message}", file=sys.stderr)
