"""Shift mappings of ReSTIR PT: hybrid (default), reconnection and random replay.

Every shift has the signature ``shift(path_samples, dst_vertices, ctx, rule) -> (f (N, 3), jac (N,),
valid (N,))``; :func:`shift_paths` also returns the shifted sample as owned by the destination.
"""
from .hybrid import ShiftResult, reconnection_geometry, shift, shift_paths
from .sample import PathSample, PrimaryHits, RcRule, is_connectable, rough_vertex

__all__ = ["ShiftResult", "reconnection_geometry", "shift", "shift_paths", "PathSample", "PrimaryHits", "RcRule", "is_connectable",
           "rough_vertex", "reconnection_shift", "random_replay_shift", "hybrid_shift"]


def hybrid_shift(path_samples, dst_vertices, ctx, roughness: float = 0.2, distance: float = 0.1,
                 jacobian_reject: float | None = None):
    """Hybrid shift: replay up to x_k, reconnect at the rc vertex x_r (ALGORITHM.md 4.1)."""
    return shift(path_samples, dst_vertices, ctx, RcRule("hybrid", roughness, distance, jacobian_reject))


def reconnection_shift(path_samples, dst_vertices, ctx, jacobian_reject: float | None = None):
    """Reconnection shift: always reconnect x'_1 -> x_2 (samples must come from a reconnection rule)."""
    return shift(path_samples, dst_vertices, ctx, RcRule("reconnection", jacobian_reject=jacobian_reject))


def random_replay_shift(path_samples, dst_vertices, ctx):
    """Random replay: the whole path re-traced with the source's random numbers, J = 1."""
    return shift(path_samples, dst_vertices, ctx, RcRule("random_replay"))
