"""The ReSTIR PT test harness (tests/test_restir_pt.py, test_restcv.py, test_environment_reuse.py): the
Cornell box at W x H with pixel-centre rays (:class:`Box`, a shared scene: :class:`SharedSceneBox`),
ReSTIR PT's settings namespace (:func:`settings`), independent sequences rendered as replica bands of one
film (:func:`run_frames`) and the 8 x 8 block z test of their mean against a converged ``pt`` reference
(:func:`z_scores`, :func:`assert_unbiased`, which states its power: torch_restcv.testing.power).

Frames are (n, P, 3) tensors, P = W H pixels; references have ``color`` and ``variance`` (H, W, 3).
"""
import dataclasses

import torch

import torch_restcv as trc
from torch_restcv.config import PTReuseSettings
from torch_restcv.integrators import FrameInputs
from torch_restcv.integrators.restir_pt import ReSTIRPT
from torch_restcv.numerics import GuardStats
from torch_restcv.sampling import Sampler
from torch_restcv.scene.camera import generate_rays
from torch_restcv.testing.cache import reference
from torch_restcv.testing.checkout import shared_scene
from torch_restcv.testing.power import IMAGE_BAR, REUSE_BAR, assert_power_of_total, emitted_image

__all__ = ["W", "H", "DEPTH", "settings", "Box", "SharedSceneBox", "box_of", "moving_cameras", "z_scores", "Z_TOTAL",
           "Z_BLOCK", "assert_unbiased", "rel_mse", "run_frames"]

W = H = 24
DEPTH = 6


def settings(**kw):
    """ReSTIR PT's settings (a real ``PTReuseSettings``): candidates only, no reuse; ``kw`` overrides."""
    base = dict(candidates=1, direct="reservoir", shift="hybrid", roughness_threshold=0.2, near_field_distance=0.1,
                jacobian_rejection=None, temporal=False, history=20.0, spatial=False, neighbors=3, radius=8.0,
                pattern="disk", spatial_rounds=1, normal_threshold=0.5, depth_threshold=0.1)
    base.update(kw)
    return PTReuseSettings(**base)


class Box:
    def __init__(self, variant):
        self.scene = trc.scenes.cornell_box(variant, width=W, height=H)
        self.cfg = trc.RenderConfig(width=W, height=H, max_depth=DEPTH, aovs=[])
        self.r = trc.Renderer(self.scene, self.cfg)
        self.ctx = self.r.ctx

    def rays(self, camera):
        pix = torch.arange(W * H)
        xy = torch.stack([(pix % W).float() + 0.5, (pix // W).float() + 0.5], -1)
        o, d = generate_rays(camera, xy, W, H)
        return o, d, self.ctx.intersector.intersect(o, d)

    def reference(self, camera):
        """Converged ``pt`` at ``camera`` (rendered once per test run, torch_restcv.testing.cache.reference). 1024 spp: the
        reference then carries ~5 % of the variance of the z-scores (the sequences the rest)."""
        scene = dataclasses.replace(self.scene, camera=camera)
        ref = reference(scene, self.cfg, spp=1024, passes=32)
        ref.emitted = torch.from_numpy(emitted_image(scene, self.cfg))     # the part no reuse pass estimates
        return ref


class SharedSceneBox(Box):
    """A shared test scene at W x H, same interface as :class:`Box`."""

    def __init__(self, rel):
        self.scene = trc.load_scene(str(shared_scene(rel)))
        self.cfg = trc.RenderConfig(width=W, height=H, max_depth=DEPTH, aovs=[])
        self.r = trc.Renderer(self.scene, self.cfg)
        self.ctx = self.r.ctx


def box_of(boxes, variant):
    """The :class:`Box` of ``variant`` in the dict ``boxes`` (a module's fixture), built on first use."""
    if variant not in boxes:
        boxes[variant] = Box(variant)
    return boxes[variant]


def moving_cameras(camera, n):
    """``n`` cameras sliding along x and y, ending at ``camera`` (its frame n - 1)."""
    cams = []
    for t in range(n):
        m = camera.to_world.clone()
        m[0, 3] += 0.02 * (t - n + 1)      # slides along x, ending at the scene's camera
        m[1, 3] += 0.01 * (t - n + 1)
        cams.append(dataclasses.replace(camera, to_world=m))
    return cams


def z_scores(frames: torch.Tensor, ref: trc.Frame, block: int = 8):
    """(z of the image total, (B,) z of block sums) of the mean of ``frames`` (F, P, 3) against ``ref``."""
    n = frames.shape[0]
    x = frames.double().view(n, H // block, block, W // block, block, 3).sum((2, 4)).reshape(n, -1)
    r = ref.color.double().view(H // block, block, W // block, block, 3).sum((1, 3)).reshape(-1)
    rv = ref.variance.double().view(H // block, block, W // block, block, 3).sum((1, 3)).reshape(-1)
    zb = (x.mean(0) - r) / torch.sqrt(x.var(0) / n + rv)
    tot = x.sum(1)
    z_all = (tot.mean() - r.sum()) / torch.sqrt(tot.var() / n + rv.sum())
    return float(z_all), zb


Z_TOTAL, Z_BLOCK = 4.0, 4.5     # the bounds on |z| of the image total and of each block


def assert_unbiased(frames, ref, label, image_bar=IMAGE_BAR, reuse_bar=REUSE_BAR):
    """No bias beyond the bounds, and the power to see one (torch_restcv.testing.power): the image total
    (summed over channels) must detect a 1 % bias of the image and 3 % of its reuse part (a test given
    other bars says why)."""
    z_all, zb = z_scores(frames, ref)
    print(f"{label}: z_all={z_all:.2f} max|z_block|={float(zb.abs().max()):.2f} mean z^2={float((zb ** 2).mean()):.2f}")
    assert abs(z_all) < Z_TOTAL, f"{label}: image total off by {z_all:.2f} standard errors"
    assert float(zb.abs().max()) < Z_BLOCK, f"{label}: worst block off by {float(zb.abs().max()):.2f} standard errors"
    assert_power_of_total(frames, ref.color, ref.variance, getattr(ref, "emitted", None), Z_TOTAL, label,
                          image_bar, reuse_bar)


def rel_mse(frames, ref):
    """relMSE of frames (F, P, 3) against ``ref.color``: mean((x - r)^2 / (r^2 + 1e-2))."""
    r = ref.color.view(1, -1, 3).double()
    return float(((frames.double() - r) ** 2 / (r ** 2 + 1e-2)).mean())


def run_frames(box, s, n, seq_len=1, cameras=None, cv_mode=None):
    """Last frame of ``n`` independent sequences of ``seq_len`` frames, (n, P, 3).

    The sequences are n replica bands of one film (``FrameInputs.view_height``: no reuse across
    bands, tests/test_replicas.py), each band with its own random numbers. ``cv_mode``: ReSTIR PT with that
    ReSTCV control-variate mode (torch_restcv.cv.CVMode) instead of plain ReSTIR PT."""
    pt = ReSTIRPT(box.ctx, s, DEPTH) if cv_mode is None else ReSTIRPT(box.ctx, s, DEPTH, cv_mode)
    cams = cameras or [box.scene.camera] * seq_len
    rays = []
    for c in cams:
        o, d, hit = box.rays(c)
        rays.append((o.repeat(n, 1), d.repeat(n, 1),
                     type(hit)(t=hit.t.repeat(n), prim=hit.prim.repeat(n), bary=hit.bary.repeat(n, 1), valid=hit.valid.repeat(n))))
    state = None
    for t in range(seq_len):
        o, d, hit = rays[t]
        frame = FrameInputs(hit=hit, o=o, d=d, camera=cams[t], prev_camera=cams[t - 1] if t else None, prev_ctx=None,
                            sampler=Sampler(11, t), guards=GuardStats(), width=W, height=H * n, view_height=H)
        res = pt.render(frame, state)
        state = res.state
    return res.color.view(n, W * H, 3)
