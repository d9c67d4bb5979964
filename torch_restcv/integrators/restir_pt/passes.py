"""What every ReSTIR PT reuse pass reads besides the reservoirs: one object instead of long argument lists."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional

from ...cv import CVRules
from ...numerics import GuardStats
from ...sampling import Sampler
from ...shift import RcRule
from ..context import RenderContext

__all__ = ["ReusePass"]


@dataclass
class ReusePass:
    """The fixed inputs of one frame's temporal and spatial passes.

    Attributes:
        ctx: this frame's scene context.
        settings: ``PTReuseSettings`` (or any object with its fields): neighbours, radius, pattern,
            history cap, rejection thresholds.
        shift_rule: the rc-vertex rule and shift of :func:`~torch_restcv.shift.shift_paths`.
        sampler: this frame's sampler.
        width, height: film size (P = width x height pixels).
        view_height: rows of one replica band (None: ``height``), see :mod:`..screen`.
        cv: the switches of the CV mode (None: Disable, plain ReSTIR PT).
        guards: counters of the numerical guards.
    """

    ctx: RenderContext
    settings: Any
    shift_rule: RcRule
    sampler: Sampler
    width: int
    height: int
    cv: Optional[CVRules] = None
    guards: Optional[GuardStats] = None
    view_height: Optional[int] = None
