"""The power of a bias test: the smallest bias of the image total, and of its reuse part, that it detects.

A bias test that passes says little unless it could have failed. Each unbiasedness test of a reuse
method states, from its own standard error, the smallest relative bias that its image-total hypothesis
rejects with probability >= ``POWER`` (0.95), and checks it against the project's bar (docs/methods.md,
"The power of the bias tests"): 1 % of the image total and 3 % of the *reuse part*, the image less the
emission seen directly at the pixel centres (the part that the reuse passes estimate; at a pixel centre
the emission seen directly is deterministic, so it carries no error of its own).

For an estimate of the image total T (per channel c, or summed over channels) with variance of the
mean s_c^2 (the spread of the n independent estimates over n, plus the reference's variance) and a test
that rejects where |z| >= z_crit, a relative bias b of the total shifts z by b T_c / s_c, so the test
rejects with probability >= POWER where

    b >= (z_crit + z_POWER) s_c / |T_c|          (z_POWER = Phi^-1(POWER) = 1.645)

(the other tail's rejections only add to it). For the reuse part R_c = T_c - E_c (E_c: emission seen
directly), the same absolute shift is b_R = b T_c / |R_c|. A test of several channels rejects when
any one does: its detectable bias is the smallest over the channels.

*Injected bias.* The tests also apply the bar to their own estimates: each estimate's reuse part is
scaled by 1 +- ``REUSE_BAR`` (x -> E + (1 +- b)(x - E)), and separately the whole estimate by
1 +- ``IMAGE_BAR``, which is what a renderer whose reuse estimate (or whole frame) is off by that
factor would have produced from the same random numbers. The test's image-total rule must reject
every one of the four. :func:`assert_powerful` does both; ``$TORCH_RESTCV_POWER_LOG`` (a file path)
collects one JSON line per test for ``scripts/power_table.py``, which writes the table of the docs.

Arrays are numpy float64 (torch tensors are converted); ``totals`` has shape (n, C): the image total
(per channel, or C = 1 summed over channels) of each of the n independent estimates.
"""
from __future__ import annotations

import dataclasses
import json
import os

import numpy as np

__all__ = ["POWER", "IMAGE_BAR", "REUSE_BAR", "STATED_MARGIN", "BiasPower", "bias_power", "assert_powerful",
           "bonferroni_z", "emitted_image", "assert_power_of_total", "state_power_of_holm_test", "assert_no_rejection"]

POWER = 0.95
IMAGE_BAR = 0.01      # a test must detect a 1 % bias of the image total ...
REUSE_BAR = 0.03      # ... and a 3 % bias of the reuse part, each with probability >= POWER
#: A test that only *states* its power (bars None: scene-specific tests whose method meets the bar in
#: its main tests) injects its own detectable bias times this margin, which must reject.
STATED_MARGIN = 1.25


@dataclasses.dataclass(frozen=True)
class BiasPower:
    """What one bias test can detect (relative biases of totals; see the module docstring).

    Attributes:
        label: the test case.
        n: independent estimates.
        z_crit: the |z| at which the test's image-total hypothesis rejects.
        z_total: the observed z of the image total (the channel with the largest |z|).
        image: smallest relative bias of the image total detected with probability >= POWER.
        reuse: the same for the reuse part (None where the image has no reuse part).
        reuse_share: R / T, the reuse part's share of the image total.
        image_bar, reuse_bar: the bars the test is held to (the injected biases); for a test that
            only states its power (``held`` False), its own detectable biases x ``STATED_MARGIN``.
        held: whether the test is held to bars given in advance (else it states its power).
        injected: z of the image total (largest |z| over channels) after each injection of a bar:
            ``{"reuse+3%": z, "reuse-3%": z, "image+1%": z, "image-1%": z}``.
    """

    label: str
    n: int
    z_crit: float
    z_total: float
    image: float
    reuse: float | None
    reuse_share: float | None
    image_bar: float
    reuse_bar: float
    injected: dict
    held: bool = True

    def summary(self) -> str:
        inj = ", ".join(f"{k} z {v:+.1f}" for k, v in self.injected.items())
        reuse = "-" if self.reuse is None else f"{100 * self.reuse:.2f} %"
        return (f"{self.label}: detects image bias {100 * self.image:.2f} %, reuse bias {reuse} "
                f"(n {self.n}, z_crit {self.z_crit:.2f}, z_total {self.z_total:+.2f}; injected: {inj})")


def _np(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().double().numpy()
    return np.asarray(x, np.float64)


def bonferroni_z(m: int, alpha: float, dof: int | None) -> float:
    """The |z| at which Holm-Bonferroni over ``m`` hypotheses at family-wise level ``alpha`` rejects a
    hypothesis for certain (its first step, p <= alpha / m; two-sided t with ``dof``, or normal)."""
    from scipy import stats

    q = alpha / (2 * max(int(m), 1))
    return float(stats.norm.isf(q) if dof is None else stats.t.isf(q, dof))


def _z_of_totals(totals: np.ndarray, ref: np.ndarray, ref_var: np.ndarray) -> np.ndarray:
    n = totals.shape[0]
    return (totals.mean(0) - ref) / np.sqrt(totals.var(0, ddof=1) / n + ref_var)


def bias_power(totals, ref_total, ref_var_total, emitted_total, z_crit: float, label: str,
               image_bar: float | None = IMAGE_BAR, reuse_bar: float | None = REUSE_BAR) -> BiasPower:
    """The power of a test whose image-total hypothesis rejects at |z| >= ``z_crit``, held to the bars
    ``image_bar`` / ``reuse_bar`` (a test with other bars than the project's says why; None: the test
    states its power and injects that, times ``STATED_MARGIN``).

    Args:
        totals: (n, C) image totals of the n independent estimates (C channels, or 1).
        ref_total: (C,) the reference's image total; ref_var_total: (C,) its variance.
        emitted_total: (C,) total of the emission seen directly (None: no reuse part is reported).
    """
    x, ref, rv = _np(totals), _np(ref_total), _np(ref_var_total)
    x = x.reshape(x.shape[0], -1)
    ref, rv = ref.reshape(-1), rv.reshape(-1)
    n = x.shape[0]
    if n < 2:
        raise ValueError(f"bias_power: need >= 2 independent estimates, got {n}")
    from scipy import stats

    sd = np.sqrt(x.var(0, ddof=1) / n + rv)
    shift = (z_crit + float(stats.norm.ppf(POWER))) * sd
    lit = np.abs(ref) > 0
    image = float(np.min(shift[lit] / np.abs(ref[lit])))
    z = _z_of_totals(x, ref, rv)
    injected = {}
    reuse = share = None
    held = image_bar is not None
    if not held:
        image_bar = round(STATED_MARGIN * image, 4)
    if emitted_total is not None:
        e = _np(emitted_total).reshape(-1)
        part = ref - e
        ok = lit & (np.abs(part) > 1e-6 * np.abs(ref))
        reuse = float(np.min(shift[ok] / np.abs(part[ok]))) if ok.any() else float("inf")
        share = float(part.sum() / ref.sum())
        if not held:
            reuse_bar = round(STATED_MARGIN * reuse, 4)
        for sign in (1, -1):
            xi = e + (1 + sign * reuse_bar) * (x - e)
            zi = _z_of_totals(xi, ref, rv)
            injected[f"reuse{'+' if sign > 0 else '-'}{100 * reuse_bar:g}%"] = float(zi[np.argmax(np.abs(zi))])
    for sign in (1, -1):
        zi = _z_of_totals((1 + sign * image_bar) * x, ref, rv)
        injected[f"image{'+' if sign > 0 else '-'}{100 * image_bar:g}%"] = float(zi[np.argmax(np.abs(zi))])
    return BiasPower(label=label, n=n, z_crit=float(z_crit), z_total=float(z[np.argmax(np.abs(z))]), image=image,
                     reuse=reuse, reuse_share=share, image_bar=float(image_bar),
                     reuse_bar=float(reuse_bar if reuse_bar is not None else float("nan")), injected=injected, held=held)


def assert_powerful(power: BiasPower) -> None:
    """Record ``power`` (``$TORCH_RESTCV_POWER_LOG``) and assert that the test meets its bars: it detects
    ``power.image_bar`` of the image and ``power.reuse_bar`` of the reuse part with probability >= POWER,
    and each injected bias makes its image-total hypothesis reject."""
    image_bar, reuse_bar = power.image_bar, power.reuse_bar
    print(power.summary())
    log = os.environ.get("TORCH_RESTCV_POWER_LOG")
    if log:
        with open(log, "a") as f:
            f.write(json.dumps(dataclasses.asdict(power)) + "\n")
    if not power.held:         # states its power: only the injection of what it states is checked
        missed = {k: v for k, v in power.injected.items() if abs(v) < power.z_crit}
        assert not missed, f"{power.label}: injected biases the test would miss (|z| < {power.z_crit:.2f}): {missed}"
        return
    assert power.image <= image_bar, (
        f"{power.label}: the test detects only image biases above {100 * power.image:.2f} % "
        f"(bar {100 * image_bar:g} %): more independent estimates needed")
    if power.reuse is not None:
        assert power.reuse <= reuse_bar, (
            f"{power.label}: the test detects only reuse-part biases above {100 * power.reuse:.2f} % "
            f"(bar {100 * reuse_bar:g} %): more independent estimates needed")
    missed = {k: v for k, v in power.injected.items() if abs(v) < power.z_crit}
    assert not missed, f"{power.label}: injected biases the test would miss (|z| < {power.z_crit:.2f}): {missed}"


def emitted_image(scene, cfg):
    """(H, W, 3) float64 emission seen directly at the pixel centres: ``pt`` at ``max_depth`` 1, one
    sample per pixel (deterministic without jitter). ``cfg``: the test's RenderConfig (its size and
    camera conventions); method, depth, jitter and sample count are set here."""
    from ..render import Renderer

    one = cfg.model_copy(update={"method": "pt", "max_depth": 1, "spp": 1, "jitter": False, "replicas": 1,
                                 "aovs": []})
    return _np(Renderer(scene, one).render_frame().color)


def state_power_of_holm_test(samples, ref, ref_var, z, dof: int, alpha: float, label: str, emitted=None,
                             image_bar: float | None = None, reuse_bar: float | None = None) -> BiasPower:
    """State (and record) the power of a Holm-Bonferroni bias test of ``torch_restcv.testing.stats``.

    Args:
        samples: (n, H, W, C) the independent estimates; ref, ref_var: (H, W, C) the reference and the
            variance of its mean; z: the test's z-scores (NaN: not a hypothesis), whose finite count is
            the family size m, so that its image totals reject at ``bonferroni_z(m, alpha, dof)``.
        emitted: (H, W, C) emission seen directly (None: the reuse part is not split off).
        image_bar, reuse_bar: bars to hold the test to (None: it states its power).
    """
    x, r, rv = _np(samples), _np(ref), _np(ref_var)
    z_crit = bonferroni_z(int(np.isfinite(_np(z)).sum()), alpha, dof)
    e = None if emitted is None else _np(emitted).sum((0, 1))
    power = bias_power(x.sum((1, 2)), r.sum((0, 1)), rv.sum((0, 1)), e, z_crit, label, image_bar, reuse_bar)
    assert_powerful(power)
    return power


def assert_power_of_total(samples, ref, ref_var, emitted, z_crit: float, label: str,
                          image_bar: float | None = IMAGE_BAR, reuse_bar: float | None = REUSE_BAR) -> BiasPower:
    """The power of a test whose one image-total hypothesis sums every pixel and channel (|z| < ``z_crit``).

    Args:
        samples: (n, ...) the independent estimates (any image shape, e.g. (n, P, 3) or (n, H, W, 3));
        ref, ref_var: the reference and the variance of its mean (the same image shape);
        emitted: the emission seen directly (the same image shape; None: no reuse part).
    """
    x = _np(samples)
    e = None if emitted is None else np.array([_np(emitted).sum()])
    power = bias_power(x.reshape(x.shape[0], -1).sum(1)[:, None], np.array([_np(ref).sum()]),
                       np.array([_np(ref_var).sum()]), e, z_crit, label, image_bar, reuse_bar)
    assert_powerful(power)
    return power


def assert_no_rejection(z: np.ndarray, dof: int, label: str, alpha: float, power=None) -> None:
    """Holm-Bonferroni over ``z`` (any shape; NaN: no test) rejects nothing at ``alpha`` (Student's t
    with ``dof``); ``power``: (samples, ref, ref_var, emitted) of a test of independent estimates,
    whose power is then stated (:func:`state_power_of_holm_test`)."""
    from .stats import holm_adjusted, p_values

    adj = holm_adjusted(p_values(z, dof))
    tested = np.abs(z[~np.isnan(z)])
    print(f"{label}: {tested.size} hypotheses, max |z| {tested.max():.2f}, min Holm p {np.nanmin(adj):.3g}")
    assert not (np.isfinite(adj) & (adj <= alpha)).any(), (
        f"{label}: Holm-Bonferroni rejects at {alpha}: z {z[np.isfinite(adj) & (adj <= alpha)].round(2).tolist()}")
    if power is not None:
        samples, ref, ref_var, emitted = power
        state_power_of_holm_test(samples, ref, ref_var, z, dof, alpha, label, emitted=emitted)
