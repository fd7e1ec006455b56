"""Determinism that travels: no CPU-dispatched NumPy or BLAS routine computes a recorded number.

NumPy's float64 transcendentals take SVML code on AVX-512 CPUs, and OpenBLAS picks its kernels by
CPU, so either would make the recorded bits machine-dependent (docs/architecture.md,
"Determinism"). Two checks: every variant reprocesses with those routines replaced by ones that
raise, and the output-path modules contain no ``@`` (which no patch can intercept).
"""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from swarmslam.common import fmath, kernels
from swarmslam.common.config import make_filter_config
from swarmslam.common.tools.replay import diff_recordings, load_recording, recorded_config, reprocess
from swarmslam.services.pose_filter import pso  # noqa: F401  (scipy.stats calls numpy at import)

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "recordings" / "reference" / "run.mcap"
DISPATCHED = [
    "sin",
    "cos",
    "tan",
    "arcsin",
    "arccos",
    "arctan",
    "arctan2",
    "sinh",
    "cosh",
    "tanh",
    "exp",
    "exp2",
    "expm1",
    "log",
    "log2",
    "log10",
    "log1p",
    "hypot",
    "power",
    "float_power",
    "cbrt",
    "dot",
    "vdot",
    "inner",
    "matmul",
    "einsum",
    "tensordot",
]
LINALG = ["cholesky", "solve", "inv", "eigh", "eig", "det", "slogdet", "norm", "svd", "qr", "lstsq", "pinv"]
OUTPUT_PATH = [
    ROOT / "common" / "models.py",
    ROOT / "common" / "kernels.py",
    ROOT / "common" / "fmath.py",
    ROOT / "common" / "association.py",
    *sorted((ROOT / "services" / "sim").glob("*.py")),
    *sorted((ROOT / "services" / "pose_filter").glob("*.py")),
    *sorted((ROOT / "services" / "mapper").glob("*.py")),
    *sorted((ROOT / "services" / "evaluator").glob("*.py")),
]
VARIANTS = [
    ("fastslam1", {}),
    ("fastslam2", {}),
    ("nf-pso", {}),
    ("pso", {"weighting": "corrected"}),
    ("covmatch", {}),
    ("anfis", {"r_statistic": "innovation"}),
    ("fastslam1", {"gate_probability": 0.99}),
    ("fastslam1", {"association": "ml"}),
    ("fastslam2", {"association": "ml"}),
    ("nf-pso", {"association": "ml"}),
]


def _forbid(name: str):
    def call(*args, **kwargs):
        raise AssertionError(f"numpy.{name} reached from the output path: use swarmslam.common.fmath")

    return call


@pytest.fixture
def dispatch_forbidden(monkeypatch):
    """NumPy's CPU-dispatched routines replaced by ones that raise (kernels loaded first: numba
    resolves ``np.*`` when it compiles, so they must not be compiled under the patch; scipy.stats,
    which the PSO imports on first use, computes constants with NumPy as it loads)."""
    import scipy.stats  # noqa: F401

    kernels.warm_up()
    fmath.dot(np.ones(2), np.ones(2))
    fmath.cholesky3(np.eye(3))
    for name in DISPATCHED:
        monkeypatch.setattr(np, name, _forbid(name))
    for name in LINALG:
        monkeypatch.setattr(np.linalg, name, _forbid("linalg." + name))


@pytest.mark.parametrize(
    ("variant", "extra"), VARIANTS, ids=[f"{v}{'-' if e else ''}{'-'.join(e)}" for v, e in VARIANTS]
)
def test_every_variant_reprocesses_without_dispatched_routines(dispatch_forbidden, tmp_path, variant, extra):
    rec = load_recording(REFERENCE)
    cfg = recorded_config(rec)
    cfg = dataclasses.replace(cfg, filter=make_filter_config(variant, particles=cfg.filter.particles, **extra))
    summary = reprocess(rec, tmp_path, cfg)
    assert summary["scans"] == 217
    if variant == "fastslam1" and not extra:
        assert diff_recordings(REFERENCE, tmp_path / "run.mcap").identical


def test_output_path_has_no_matrix_operator():
    found = []
    for path in OUTPUT_PATH:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.BinOp | ast.AugAssign) and isinstance(node.op, ast.MatMult):
                found.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert not found, "matrix products through BLAS on the output path (use fmath.matmul): " + ", ".join(found)
