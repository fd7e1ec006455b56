"""The run configuration of the smoother variants (``isam2``, ``batch``), without importing GTSAM:
the command line and the experiments build it."""

from __future__ import annotations

import dataclasses
from typing import Any

from swarmslam.common.config import FilterConfig, make_filter_config
from swarmslam.common.topology import smoother_alone


def filter_config(variant: str, **fields: Any) -> FilterConfig:
    """``make_filter_config``, with the smoother variants too: they keep FastSLAM 1.0's filter fields
    (the smoother reads the noise models and the association settings) under their own name."""
    if smoother_alone(variant):
        fields.pop("sampler", None)
        fields.pop("adapt_r", None)
        return dataclasses.replace(make_filter_config("fastslam1", **fields), variant=variant)
    return make_filter_config(variant, **fields)
