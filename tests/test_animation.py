"""Animation (scene/animation.py) and its use by the Renderer: camera paths, keyframed shapes, exact
motion vectors for moving objects, ReSTIR PT and the CV modes (restcv, stcv) staying unbiased, block
by block, when shapes move, and the shipped moving-camera job."""
import dataclasses
import math

import numpy as np
import pytest
import torch

import torch_restcv as trc
from torch_restcv.accel import Hit
from torch_restcv.scene.animation import Animation, CameraPath, dolly, orbit, parse_animation
from torch_restcv.scene.camera import generate_rays, tan_half_fov
from torch_restcv.testing.cache import reference
from torch_restcv.testing.checkout import REPO, shared_scene
from torch_restcv.testing.power import assert_power_of_total, emitted_image


def _box(w=16, h=16):
    return trc.scenes.cornell_box(width=w, height=h)


def _slide(dx_per_frame, frames=8, shape="tall_box"):
    return Animation(objects={shape: {"keyframes": [{"frame": 0}, {"frame": frames, "translate": [dx_per_frame * frames, 0, 0]}]}})


# ---- Camera paths ------------------------------------------------------------------------------
def test_camera_keyframes_interpolate_and_hold():
    base = _box().camera
    anim = Animation(camera={"keyframes": [
        {"frame": 0, "origin": [0, 0, 4], "target": [0, 0, 0], "fov": 40},
        {"frame": 10, "origin": [2, 0, 4], "target": [2, 0, 0], "fov": 60}]})
    c5 = anim.camera_at(5, base)
    assert torch.allclose(c5.to_world[:3, 3], torch.tensor([1.0, 0, 4], dtype=torch.float64))
    assert torch.allclose(c5.to_world[:3, 2], torch.tensor([0.0, 0, -1], dtype=torch.float64))
    assert c5.fov == pytest.approx(50.0) and c5.width == base.width
    assert torch.allclose(anim.camera_at(-3, base).to_world[:3, 3], torch.tensor([0.0, 0, 4], dtype=torch.float64))
    assert torch.allclose(anim.camera_at(99, base).to_world[:3, 3], torch.tensor([2.0, 0, 4], dtype=torch.float64))
    # Mitsuba convention: local +X is image left; looking down -z with up +y, left is -x (as the Cornell box's camera).
    assert torch.allclose(c5.to_world[:3, 0], torch.tensor([-1.0, 0, 0], dtype=torch.float64))
    # No camera path: the base camera object itself (motion vectors then know nothing moved).
    assert Animation().camera_at(3, base) is base
    mats = [np.eye(4), np.eye(4) * 2]
    mats[1][3, 3] = 1
    cm = Animation(camera=CameraPath(matrices=[m.tolist() for m in mats]))
    assert float(cm.camera_at(7, base).to_world[0, 0]) == 2.0


def test_orbit_and_dolly_helpers():
    base = _box().camera
    a = Animation(camera=orbit(center=(0, 1, 0), radius=4, height=0.5, degrees_per_frame=0.5))
    m0 = a.camera_at(0, base).to_world
    assert torch.allclose(m0[:3, 3], torch.tensor([0.0, 1.5, 4.0], dtype=torch.float64))
    m90 = a.camera_at(180, base).to_world                   # 180 frames x 0.5 deg = 90 deg
    assert torch.allclose(m90[:3, 3], torch.tensor([4.0, 1.5, 0.0], dtype=torch.float64), atol=1e-12)
    fwd = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64) - m90[:3, 3]
    assert torch.allclose(m90[:3, 2], fwd / fwd.norm())
    d = Animation(camera=dolly(start=(0, 0, 4), end=(1, 0, 2), frames=5))
    assert torch.allclose(d.camera_at(2, base).to_world[:3, 3], torch.tensor([0.5, 0, 3], dtype=torch.float64))
    assert torch.allclose(d.camera_at(4, base).to_world[:3, 3], torch.tensor([1.0, 0, 2], dtype=torch.float64))
    assert torch.allclose(d.camera_at(9, base).to_world[:3, 3], torch.tensor([1.0, 0, 2], dtype=torch.float64))
    assert torch.equal(d.camera_at(2, base).to_world[:3, :3], base.to_world[:3, :3])   # orientation kept
    with pytest.raises(trc.ConfigError, match="exactly one"):
        parse_animation({"camera": {"orbit": {"center": [0, 0, 0], "radius": 1, "degrees_per_frame": 1},
                                    "dolly": {"start": [0, 0, 0], "end": [1, 0, 0], "frames": 2}}})
    with pytest.raises(trc.ConfigError, match="increasing"):
        parse_animation({"objects": {"x": {"keyframes": [{"frame": 2}, {"frame": 1}]}}})


# ---- Keyframed shapes --------------------------------------------------------------------------
def test_object_keyframes_move_only_the_named_shape():
    scene = _box()
    s = scene.shape_names.index("tall_box")
    mine = scene.shape_id == s
    anim = Animation(objects={"tall_box": {"keyframes": [
        {"frame": 0}, {"frame": 4, "translate": [0.2, 0, -0.4], "rotate": [0, 90, 0]}]}})
    v, n = anim.vertices_at(2, scene)
    assert torch.equal(v[~mine], scene.vertices[~mine]) and torch.equal(n[~mine], scene.normals[~mine])
    # Rotation of 45 deg about y through the bounding-box centre, then half the translation.
    pv = scene.vertices[mine].reshape(-1, 3).double()
    c = (pv.amin(0) + pv.amax(0)) / 2
    r = torch.tensor([[math.cos(math.pi / 4), 0, math.sin(math.pi / 4)], [0, 1, 0],
                      [-math.sin(math.pi / 4), 0, math.cos(math.pi / 4)]], dtype=torch.float64)
    want = (pv - c) @ r.T + c + torch.tensor([0.1, 0, -0.2], dtype=torch.float64)
    assert torch.allclose(v[mine].reshape(-1, 3).double(), want, atol=1e-5)
    want_n = scene.normals[mine].reshape(-1, 3).double() @ r.T
    assert torch.allclose(n[mine].reshape(-1, 3).double(), want_n, atol=1e-5)
    v0, _ = anim.vertices_at(0, scene)
    assert torch.equal(v0, scene.vertices.float())
    with pytest.raises(trc.ConfigError, match="no shape of that name"):
        trc.Renderer(scene, trc.RenderConfig(spp=1), animation={"objects": {"teapot": {"keyframes": [{"frame": 0}]}}})


def test_static_scenes_pay_nothing():
    scene = _box()
    r = trc.Renderer(scene, trc.RenderConfig(spp=1, max_depth=2), animation={"camera": {"dolly": {
        "start": [0, 0, 3.9], "end": [0.1, 0, 3.9], "frames": 3}}})
    geom, isect = r.ctx.geometry, r.ctx.intersector
    for _ in range(3):
        f = r.render_frame()
    assert r.ctx.geometry is geom and r.ctx.intersector is isect and r.ctx_prev is None
    assert "time.animate" in f.stats
    # Keyframes that end: no rebuild once the shape stops; no animation: no animate stage at all.
    r = trc.Renderer(scene, trc.RenderConfig(spp=1, max_depth=2), animation=_slide(0.05, frames=1))
    r.render_frame()
    r.render_frame()
    assert r.ctx_prev is not None
    g1 = r.ctx.geometry
    r.render_frame()
    assert r.ctx.geometry is g1 and r.ctx_prev is None
    assert "time.animate" not in trc.Renderer(scene, trc.RenderConfig(spp=1, max_depth=2)).render_frame().stats


# ---- Motion vectors ----------------------------------------------------------------------------
def _primary(r, camera):
    W, H = r.width, r.height
    pix = torch.arange(W * H)
    xy = torch.stack([(pix % W).float() + 0.5, (pix // W).float() + 0.5], -1)
    o, d = generate_rays(camera, xy, W, H)
    hit = r.ctx.intersector.intersect(o, d)
    return hit, o + d * hit.t.clamp_max(1e9).unsqueeze(-1)


@pytest.mark.parametrize("camera_moves", [False, True])
def test_motion_vectors_for_a_moving_object(camera_moves):
    W, H, dx = 48, 48, 0.05
    scene = _box(W, H)
    anim = _slide(dx)
    if camera_moves:
        anim = anim.model_copy(update={"camera": dolly(start=(0, 0, 3.9), end=(0.7, 0.35, 3.9), frames=8)})
    r = trc.Renderer(scene, trc.RenderConfig(spp=1, max_depth=1, aovs=["motion"]), animation=anim)
    f0 = r.render_frame()
    assert torch.equal(f0.aovs["motion"], torch.zeros(H, W, 2))
    f1 = r.render_frame()
    mv = f1.aovs["motion"].view(-1, 2).double()
    hit, p = _primary(r, r.camera)
    box = hit.valid & (scene.shape_id[hit.prim.clamp_min(0)] == scene.shape_names.index("tall_box"))
    assert int(box.sum()) > 50
    # Analytic: the camera looks down -z from (cx, cy, 3.9) with local +x = world -x, so film x grows
    # with world x and film y shrinks with world y: a point that moved by Δ relative to the camera has
    # motion (previous - current) = (-Δx W / (2 tan_x z), Δy H / (2 tan_y z)), z = 3.9 - p_z.
    tx, ty = tan_half_fov(scene.camera, W, H)
    z = (3.9 - p[:, 2]).double()
    dcam = torch.tensor([0.1, 0.05, 0.0]) if camera_moves else torch.zeros(3)   # camera step between frames
    # Relative to the camera the box moves by (dx - dcam_x, -dcam_y), static geometry by -dcam.
    rel_x = torch.where(box, torch.full_like(z, dx), torch.zeros_like(z)) - float(dcam[0])
    rel_y = -float(dcam[1]) * torch.ones_like(z)
    want = torch.stack([-rel_x * W / (2 * tx * z), rel_y * H / (2 * ty * z)], -1)    # current -> previous
    sel = box if not camera_moves else hit.valid
    assert torch.allclose(mv[sel], want[sel], atol=2e-3), float((mv[sel] - want[sel]).abs().max())
    if not camera_moves:
        assert torch.equal(mv[~box], torch.zeros_like(mv[~box]))   # static geometry, static camera
        assert float(mv[box, 0].abs().min()) > 0.1


# ---- ReSTIR PT and the CV modes with a moving object -----------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("method", ["restir_pt", "restcv", "stcv"])
def test_unbiased_with_a_moving_object(method):
    """Mean of the 3rd frame over independent sequences (temporal + spatial reuse, the tall box sliding
    0.06 per frame) matches a ``pt`` reference of that frame's geometry: the image total within 4 and
    every 8 x 8 block (per channel) within 4.5 standard errors (from the spread of the 128 sequences plus
    the reference's own; the bounds of tests/test_restir_pt.py). 128 sequences (the replicas of one
    render): the total then detects a 1 % bias of the image and 3 % of its reuse part (24 gave 1.4-1.8 %
    and 3.8-5 %). Blocks, not only the total: a bias at
    the box's edges (disocclusion, shifts into last frame's geometry) cancels in an image total."""
    W = H = 16
    n, seq, dx, b = 128, 3, 0.06, 8
    scene = _box(W, H)
    anim = _slide(dx)
    cfg = trc.RenderConfig(method=method, width=W, height=H, max_depth=4, aovs=[], negative="keep",
                           pt_reuse={"radius": 6.0, "neighbors": 3})
    # The n sequences are the replicas of one render (independent: tests/test_replicas.py).
    r = trc.Renderer(scene, cfg.model_copy(update={"seed": 100, "replicas": n}), animation=anim)
    for _ in range(seq):
        f = r.render_frame()
    assert r.ctx_prev is not None and r.ctx_prev.intersector is not r.ctx.intersector
    assert f.stats["restir_pt.temporal_reused"] > n * W * H * 0.5          # temporal reuse did run on most pixels
    v, nrm = anim.vertices_at(seq - 1, scene)
    posed = dataclasses.replace(scene, vertices=v, normals=nrm)
    ref_cfg = trc.RenderConfig(width=W, height=H, max_depth=4, aovs=[])
    ref = reference(posed, ref_cfg, spp=1024, passes=32)
    x = f.color.double()
    assert x.shape == (n, H, W, 3), x.shape
    rc, rv = ref.color.double(), ref.variance.double()

    def blocks(t):
        return t.reshape(*t.shape[:-3], H // b, b, W // b, b, 3).sum((-4, -2)).flatten(-3)

    xb = blocks(x)
    zb = (xb.mean(0) - blocks(rc)) / torch.sqrt(xb.var(0) / n + blocks(rv))
    tot = x.sum((1, 2, 3))
    z = float((tot.mean() - rc.sum()) / torch.sqrt(tot.var() / n + rv.sum()))
    print(f"{method} moving object: z_total = {z:+.2f}, worst block |z| = {float(zb.abs().max()):.2f} of {zb.numel()}")
    assert abs(z) < 4.0
    assert float(zb.abs().max()) < 4.5, zb
    # ... and the power to see a bias of the total: 1 % of the image, 3 % of its reuse part (testing.power).
    assert_power_of_total(x, rc, rv, emitted_image(posed, ref_cfg), 4.0, f"{method} moving object")


# ---- The shipped job ----------------------------------------------------------------------------
def test_shipped_moving_camera_config_renders(tmp_path):
    shared_scene("veach-ajar/scene.xml")
    from torch_restcv.cli import main
    from torch_restcv.jobs import load_job

    cfg = REPO / "configs" / "veach_ajar_moving.yaml"
    job = load_job(cfg)
    assert job.render.method == "restir_pt" and job.animation is not None and job.animation.camera is not None
    assert main(["render", str(cfg), "--set", "frames=2", "--set", "render.width=32", "--set", "render.height=18",
                 "--set", f"output.dir={tmp_path}", "-q"]) == 0
    assert len(list(tmp_path.glob("*.exr"))) == 2
