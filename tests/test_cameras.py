"""``thinlens`` and ``orthographic`` sensors against Mitsuba 3 (torch_restcv/scene/camera.py).

* Rays: the loader's camera of a sensor dict generates, for the same film positions and aperture
  samples, the rays of Mitsuba's ``sensor.sample_ray`` for that dict (several fovs / axes / aspects,
  to_world with scale for the orthographic one, near_clip); a wrong convention (a mirrored lens, an
  orthographic y extent without the aspect) would be rejected.
* Projection: ``project_to_film`` gives back the film position of points on the rays (orthographic),
  and of the focus-plane point of every lens sample (thin lens).
* Images: ``pt`` with jitter against Mitsuba's ``path`` with a box filter, block z-tests from both
  standard errors (Holm over blocks), each with a wrong-convention render that the same test rejects.
* Reuse: ``thinlens`` is a ConfigError in the V-buffer methods; ``orthographic`` reprojects (motion
  vectors exact for a sideways dolly) and restir_di / restir_pt / restcv under a moving orthographic
  camera are unbiased against ``pt``.
"""
from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import torch

import torch_restcv as trc
from torch_restcv.bench.mitsuba import to_mitsuba_dict
from torch_restcv.errors import ConfigError, SceneError
from torch_restcv.scene.builtin import cornell_box_dict
from torch_restcv.scene.camera import generate_rays, project_to_film
from torch_restcv.scene.loader import load_scene
from torch_restcv.scene.transforms import look_at, scale
from torch_restcv.testing.power import IMAGE_BAR, REUSE_BAR, emitted_image, state_power_of_holm_test
from torch_restcv.testing.stats import holm_reject, p_values, z_scores, z_scores_of_means

RECT = {"type": "rectangle", "bsdf": {"type": "diffuse"}}


def sensor_dict(kind: str, width: int, height: int, to_world: np.ndarray, **params) -> dict:
    return {"type": kind, "to_world": to_world.tolist(), **params,
            "film": {"type": "hdrfilm", "width": width, "height": height, "rfilter": {"type": "box"}}}


def loaded_camera(sensor: dict):
    """Our loader's camera for a sensor dict (in a one-rectangle scene)."""
    return load_scene({"type": "scene", "sensor": copy.deepcopy(sensor), "rect": RECT}).camera


def mitsuba_rays(mi, sensor: dict, film_uv: np.ndarray, aperture: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) origins and directions of Mitsuba's ``sample_ray`` at film positions ``film_uv`` (N, 2) in
    [0, 1)^2 and aperture samples (N, 2)."""
    s = mi.load_dict(to_mitsuba_dict(copy.deepcopy(sensor), mi))
    o, d = [], []
    for uv, ap in zip(film_uv.tolist(), aperture.tolist()):
        ray, _ = s.sample_ray(0.0, 0.5, mi.ScalarPoint2f(*uv), mi.ScalarPoint2f(*ap))
        o.append(np.array(ray.o))
        d.append(np.array(ray.d))
    return np.array(o), np.array(d)


def samples(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    uv = rng.random((n, 2))
    uv[:4] = [[0.0, 0.0], [0.999, 0.999], [0.5, 0.5], [0.02, 0.97]]       # corners and centre
    ap = rng.random((n, 2))
    ap[:4] = [[0.5, 0.5], [0.0, 0.0], [0.999, 0.3], [0.25, 0.9]]          # lens centre and rim
    return uv, ap


def ours(cam, uv: np.ndarray, ap: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    W, H = cam.width, cam.height
    xy = torch.from_numpy(uv).float() * torch.tensor([float(W), float(H)])
    o, d = generate_rays(cam, xy, W, H, torch.from_numpy(ap).float())
    return o.double().numpy(), d.double().numpy()


def assert_close(a, b, what):
    err = float(np.abs(a - b).max())
    assert err < 2e-5 * max(1.0, float(np.abs(b).max())), f"{what}: max |ours - Mitsuba| = {err:.3g}"


LOOK = look_at([1.0, 2.0, 3.0], [0.0, 0.5, 0.0], [0.0, 1.0, 0.0])

THINLENS = [  # (width, height, parameters)
    (40, 24, {"fov": 35.0, "fov_axis": "x", "aperture_radius": 0.2, "focus_distance": 2.5, "near_clip": 0.05}),
    (24, 40, {"fov": 60.0, "fov_axis": "y", "aperture_radius": 0.5, "focus_distance": 7.0}),
    (32, 32, {"fov": 20.0, "fov_axis": "diagonal", "aperture_radius": 0.05, "focus_distance": 1.0, "near_clip": 0.3}),
    (40, 24, {"fov": 50.0, "fov_axis": "smaller", "aperture_radius": 0.1, "far_clip": 50.0}),  # focus = far_clip
    (24, 40, {"fov": 50.0, "fov_axis": "larger", "aperture_radius": 0.3, "focus_distance": 3.0}),
    (40, 24, {"focal_length": "28mm", "aperture_radius": 0.15, "focus_distance": 4.0, "near_clip": 0.1}),
]
ORTHO = [  # (width, height, scale of to_world, near_clip)
    (40, 24, [1.0, 1.0, 1.0], None),
    (24, 40, [2.5, 2.5, 1.0], 0.2),
    (32, 32, [0.7, 1.8, 3.0], 0.5),    # non-uniform, z scaled: the near plane is in camera space
    (40, 24, [4.0, 1.5, 0.5], 1e-3),
]


@pytest.mark.parametrize("case", range(len(THINLENS)))
def test_thinlens_rays_match_mitsuba(mi, case):
    W, H, params = THINLENS[case]
    sensor = sensor_dict("thinlens", W, H, LOOK, **params)
    cam = loaded_camera(sensor)
    assert cam.type == "thinlens" and cam.aperture_radius == params["aperture_radius"]
    uv, ap = samples(48, case)
    o_mi, d_mi = mitsuba_rays(mi, sensor, uv, ap)
    o, d = ours(cam, uv, ap)
    assert_close(o, o_mi, "origins")
    assert_close(d, d_mi, "directions")
    # Can fail: a lens mirrored through its centre (aperture 1 - u) moves the origins by up to 2 R
    o_bad, _ = ours(cam, uv, 1.0 - ap)
    assert float(np.abs(o_bad - o_mi).max()) > 0.5 * params["aperture_radius"]


@pytest.mark.parametrize("case", range(len(ORTHO)))
def test_orthographic_rays_match_mitsuba(mi, case):
    W, H, s, near = ORTHO[case]
    m = LOOK @ scale(s)
    sensor = sensor_dict("orthographic", W, H, m, **({} if near is None else {"near_clip": near}))
    cam = loaded_camera(sensor)
    assert cam.type == "orthographic"
    uv, ap = samples(48, 10 + case)
    o_mi, d_mi = mitsuba_rays(mi, sensor, uv, ap)
    o, d = ours(cam, uv, ap)
    assert_close(o, o_mi, "origins")
    assert_close(d, d_mi, "directions")
    # Can fail: a y extent of [-1, 1] (no aspect) would be a different view wherever W != H
    if W != H:
        bad = dataclasses.replace(cam, to_world=cam.to_world @ torch.diag(torch.tensor([1.0, W / H, 1.0, 1.0],
                                                                                         dtype=torch.float64)))
        o_bad, _ = ours(bad, uv, ap)
        assert float(np.abs(o_bad - o_mi).max()) > 0.1


def test_thinlens_lens_centre_is_the_perspective_ray():
    """The V-buffer of a thin lens holds its chief rays: the lens centre's ray is the pinhole's."""
    cam = loaded_camera(sensor_dict("thinlens", 40, 24, LOOK, fov=40.0, aperture_radius=0.3, focus_distance=2.0))
    uv, _ = samples(32, 3)
    o, d = ours(cam, uv, np.full_like(uv, 0.5))
    o_p, d_p = ours(dataclasses.replace(cam, type="perspective"), uv, np.full_like(uv, 0.5))
    assert np.allclose(o, o_p, atol=1e-6) and np.allclose(d, d_p, atol=1e-6)
    o_c, d_c = generate_rays(cam, torch.from_numpy(uv).float() * torch.tensor([40.0, 24.0]), 40, 24)  # no aperture
    assert np.allclose(o_c.double().numpy(), o_p, atol=1e-6)


def test_projection_round_trip():
    W, H = 40, 24
    ortho = loaded_camera(sensor_dict("orthographic", W, H, LOOK @ scale([1.7, 0.9, 2.0]), near_clip=0.25))
    uv, ap = samples(200, 4)
    xy = torch.from_numpy(uv).float() * torch.tensor([float(W), float(H)])
    o, d = generate_rays(ortho, xy, W, H)
    t = torch.linspace(0.01, 6.0, xy.shape[0])[:, None]
    back, front = project_to_film(ortho, o + d * t, W, H)
    assert bool(front.all()) and torch.allclose(back, xy, atol=2e-4), float((back - xy).abs().max())
    _, front = project_to_film(ortho, o - d * 0.1, W, H)       # behind the near plane, where rays start
    assert not bool(front.any())
    # Thin lens: every lens point's ray meets the chief ray on the focus plane z = focus_distance
    # (camera space), which projects back to the film position; off that plane it does not.
    lens = loaded_camera(sensor_dict("thinlens", W, H, LOOK, fov=45.0, aperture_radius=0.4, focus_distance=3.0))
    o, d = generate_rays(lens, xy, W, H, torch.from_numpy(ap).float())
    m = lens.to_world.float()
    axis, centre = m[:3, 2], m[:3, 3]
    t_focus = ((centre + 3.0 * axis - o) @ axis) / (d @ axis)
    back, front = project_to_film(lens, o + d * t_focus[:, None], W, H)
    assert bool(front.all()) and torch.allclose(back, xy, atol=2e-3), float((back - xy).abs().max())
    off, _ = project_to_film(lens, o + d * (0.5 * t_focus[:, None]), W, H)
    assert float((off - xy).abs().max()) > 1.0


def test_loader_parameters_and_errors():
    cam = loaded_camera(sensor_dict("thinlens", 32, 32, LOOK, fov=30.0, aperture_radius=0.1))
    assert cam.focus_distance == 1e4                 # Mitsuba: focus_distance defaults to far_clip
    cam = loaded_camera(sensor_dict("orthographic", 32, 16, LOOK @ scale([3.0, 3.0, 1.0])))
    assert torch.allclose(cam.to_world.norm(dim=0)[:3], torch.tensor([3.0, 3.0, 1.0], dtype=torch.float64))
    bad = [
        (sensor_dict("thinlens", 8, 8, LOOK, fov=30.0), r"needs 'aperture_radius'"),
        (sensor_dict("thinlens", 8, 8, LOOK, aperture_radius=-0.1), r"aperture_radius must be a finite distance >= 0"),
        (sensor_dict("thinlens", 8, 8, LOOK, aperture_radius=0.1, focus_distance=0), r"focus_distance .* > 0"),
        (sensor_dict("thinlens", 8, 8, LOOK @ scale(2.0), aperture_radius=0.1), r"must not scale"),
        (sensor_dict("orthographic", 8, 8, LOOK, fov=30.0), r"parameter 'fov' of a 'orthographic' sensor"),
        (sensor_dict("orthographic", 8, 8, LOOK @ scale([1.0, 0.0, 1.0])), r"singular"),
        (sensor_dict("perspective", 8, 8, LOOK, aperture_radius=0.1), r"parameter 'aperture_radius'"),
        (sensor_dict("radiancemeter", 8, 8, LOOK), r"'radiancemeter' is not supported .*thinlens, orthographic"),
    ]
    for sensor, why in bad:
        with pytest.raises(SceneError, match=why):
            loaded_camera(sensor)


def test_yaml_cameras(tmp_path):
    p = tmp_path / "s.yaml"
    p.write_text("camera: {type: orthographic, origin: [0, 0, 4], target: [0, 0, 0], extent: [2, 3],"
                 " width: 8, height: 4}\nshapes: [{type: rectangle}]\n")
    cam = load_scene(p).camera
    assert cam.type == "orthographic"
    assert torch.allclose(cam.to_world.norm(dim=0)[:3], torch.tensor([2.0, 3.0, 1.0], dtype=torch.float64))
    p.write_text("camera: {type: thinlens, origin: [0, 0, 4], target: [0, 0, 0], aperture_radius: 0.2,"
                 " focus_distance: 4, fov: 30}\nshapes: [{type: rectangle}]\n")
    cam = load_scene(p).camera
    assert (cam.type, cam.aperture_radius, cam.focus_distance, cam.fov) == ("thinlens", 0.2, 4.0, 30.0)
    p.write_text("camera: {type: orthographic, origin: [0, 0, 4], target: [0, 0, 0], fov: 30}\n"
                 "shapes: [{type: rectangle}]\n")
    with pytest.raises(SceneError, match=r"s\.yaml: camera.*fov.*'orthographic'"):
        load_scene(p)


# ---- Images against Mitsuba's path tracer ---------------------------------------------------------
W_IMG, H_IMG, DEPTH = 24, 16, 4


def box_scene(kind: str) -> dict:
    d = cornell_box_dict("diffuse", W_IMG, H_IMG, DEPTH)
    film = d["sensor"]["film"]
    if kind == "thinlens":   # focused in front of the boxes: the walls, boxes and light edges are blurred
        d["sensor"] = sensor_dict("thinlens", W_IMG, H_IMG, look_at([0.3, 0.1, 3.9], [0.0, -0.2, 0.0], [0.0, 1.0, 0.0]),
                                  fov=45.0, fov_axis="y", aperture_radius=0.6, focus_distance=2.5, near_clip=0.5)
    else:                    # the box fills the view; 1.3 z scale: the near plane is 0.65 in front
        d["sensor"] = sensor_dict("orthographic", W_IMG, H_IMG,
                                  look_at([0.3, 0.2, 3.9], [0.0, 0.0, 0.0], [0.0, 1.0, 0.0]) @ scale([1.05, 1.2, 1.3]),
                                  near_clip=0.5)
    d["sensor"]["film"] = film
    return d


def image_rejections(mean, var, ref, ref_var, alpha=1e-3):
    """(rejected, z): Holm over the 4 x 4 blocks and the image total, per channel, of two means given
    with the variances of their means (15 degrees of freedom: the smaller of the two pass counts)."""
    z = z_scores_of_means(mean, var, ref, ref_var, 4)
    return holm_reject(p_values(z, 15), alpha), z


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["thinlens", "orthographic"])
def test_image_matches_mitsuba(mi, kind):
    d = box_scene(kind)
    msc = mi.load_dict(to_mitsuba_dict(copy.deepcopy(d), mi))
    imgs = np.stack([np.array(mi.render(msc, spp=64, seed=s), dtype=np.float64)[..., :3] for s in range(16)])
    ref, ref_var = imgs.mean(0), imgs.var(0, ddof=1) / imgs.shape[0]
    scene = load_scene(d)
    cfg = trc.RenderConfig(method="pt", width=W_IMG, height=H_IMG, max_depth=DEPTH, jitter=True, seed=7, aovs=[])

    def render(s):
        f = trc.render_reference(s, cfg, spp=1024, passes=16)
        return f.color.numpy().astype(np.float64), f.variance.numpy().astype(np.float64)

    rej, z = image_rejections(*render(scene), ref, ref_var)
    print(f"\n[{kind} vs Mitsuba] image z {np.round(z[-1], 2)}, worst block |z| {np.nanmax(np.abs(z[:-1])):.2f}")
    assert float(ref.mean()) > 0.02 and not np.isinf(z).any() and np.isfinite(z).mean() > 0.5
    assert not rej.any(), f"{int(rej.sum())} block-channels differ: z = {np.round(z, 2)}"
    # Can fail: the same test rejects a pinhole (no depth of field) / an orthographic view whose y
    # extent ignores the aspect.
    cam = scene.camera
    if kind == "thinlens":
        wrong = dataclasses.replace(cam, type="perspective")
    else:
        wrong = dataclasses.replace(cam, to_world=cam.to_world @ torch.diag(
            torch.tensor([1.0, W_IMG / H_IMG, 1.0, 1.0], dtype=torch.float64)))
    rej_wrong, _ = image_rejections(*render(dataclasses.replace(scene, camera=wrong)), ref, ref_var)
    assert rej_wrong.any()


def test_pt_thinlens_is_seeded_and_samples_the_lens_without_jitter():
    scene = load_scene(box_scene("thinlens"))
    cfg = trc.RenderConfig(method="pt", width=W_IMG, height=H_IMG, max_depth=2, spp=4, seed=3, aovs=[])
    a, b = (trc.Renderer(scene, cfg).render_frame().color for _ in range(2))
    assert torch.equal(a, b)
    other = trc.Renderer(scene, cfg.model_copy(update={"seed": 4})).render_frame().color
    assert not torch.equal(a, other)
    # Without jitter each sample still takes its own lens point: not the chief rays' (pinhole) image
    pinhole = dataclasses.replace(scene, camera=dataclasses.replace(scene.camera, type="perspective"))
    assert not torch.allclose(a, trc.Renderer(pinhole, cfg).render_frame().color, atol=1e-3)


# ---- Reuse methods --------------------------------------------------------------------------------
@pytest.mark.parametrize("method", ["restir_di", "restir_pt", "restcv"])
def test_reuse_methods_refuse_thinlens(method):
    scene = load_scene(box_scene("thinlens"))
    cfg = trc.RenderConfig(method=method, width=8, height=8, aovs=[])
    with pytest.raises(ConfigError, match=rf"sensor type 'thinlens' is not supported by method '{method}'"):
        trc.Renderer(scene, cfg)
    r = trc.Renderer(load_scene(box_scene("orthographic")), cfg)   # set_camera checks too
    with pytest.raises(ConfigError, match="thinlens"):
        r.set_camera(scene.camera)


def test_orthographic_motion_vectors_of_a_sideways_dolly():
    """A dolly along camera x by dx (orientation and extent kept) moves every point by
    dx / extent_x * W / 2 pixels, camera +x being image left: motion = last frame - this frame."""
    W, H, ext, dx = 16, 12, 0.9, 0.3
    d = box_scene("orthographic")
    d["sensor"] = sensor_dict("orthographic", W, H, look_at([0.0, 0.0, 3.9], [0.0, 0.0, 0.0], [0.0, 1.0, 0.0])
                              @ scale([ext, ext, 1.0]))
    scene = load_scene(d)
    x_axis = scene.camera.to_world[:3, 0] / ext
    start = scene.camera.to_world[:3, 3]
    anim = {"camera": {"dolly": {"start": start.tolist(), "end": (start + dx * x_axis).tolist(), "frames": 2}}}
    r = trc.Renderer(scene, trc.RenderConfig(method="restir_pt", width=W, height=H, aovs=["motion", "depth"]),
                     animation=anim)
    r.render_frame()
    f = r.render_frame()
    mv = f.aovs["motion"].reshape(-1, 2)
    hit = f.aovs["depth"].reshape(-1) > 0          # (the leftmost columns now look past the box)
    assert hit.float().mean() > 0.8
    want = torch.tensor([-dx / ext * W / 2, 0.0])
    assert torch.allclose(mv[hit], want.expand_as(mv[hit]), atol=1e-3), mv[hit][:4]
    assert torch.allclose(r.camera.to_world.norm(dim=0)[:3], torch.tensor([ext, ext, 1.0], dtype=torch.float64))


NSEQ, FRAMES, RES = 512, 3, 16
ORBIT = {"camera": {"orbit": {"center": [0.0, 0.0, 0.0], "radius": 3.9, "height": 0.2, "degrees_per_frame": 1.5,
                              "start_degrees": 4.0}}}


@pytest.fixture(scope="module")
def ortho_box():
    """The orthographic box (extent 1.05 x 1.2), the same posed where the orbit has it at the last
    frame, the config, and a cache of ``pt``'s converged images there by max_depth."""
    d = box_scene("orthographic")
    d["sensor"] = sensor_dict("orthographic", RES, RES, look_at([0.0, 0.2, 3.9], [0.0, 0.0, 0.0], [0.0, 1.0, 0.0])
                              @ scale([1.05, 1.2, 1.0]), near_clip=0.5)
    scene = load_scene(d)
    cfg = trc.RenderConfig(width=RES, height=RES, aovs=[], threads=1, negative="keep",
                           pt_reuse={"radius": 6.0, "neighbors": 3}, di={"radius": 6.0})
    from torch_restcv.scene.animation import parse_animation

    last = parse_animation(ORBIT).camera_at(FRAMES - 1, scene.camera)
    assert torch.allclose(last.to_world.norm(dim=0)[:3], scene.camera.to_world.norm(dim=0)[:3])   # extent kept
    return scene, dataclasses.replace(scene, camera=last), cfg, {}


@pytest.mark.slow
@pytest.mark.parametrize("method", ["restir_di", "restir_pt", "restcv"])
def test_orthographic_reuse_unbiased(ortho_box, method):
    """Last frame of NSEQ independent sequences (replicas; temporal + spatial reuse, the orthographic
    camera orbiting, so temporal reuse reprojects with the orthographic projection) against ``pt``
    (max_depth 2 for ReSTIR DI's direct light): Holm over the 4 x 4 blocks and the image total per
    channel at family-wise alpha = 1e-3. 512 sequences and a 4096-spp reference: the image total then
    detects a 1 % bias of the image and 3 % of its reuse part (the project's bars, testing.power; 64
    sequences detected only 1-2.5 %)."""
    scene, posed, cfg, refs = ortho_box
    cfg = cfg.model_copy(update={"max_depth": 2 if method == "restir_di" else DEPTH})
    if cfg.max_depth not in refs:
        ref = trc.render_reference(posed, cfg.model_copy(update={"method": "pt", "seed": 5}), spp=4096, passes=32)
        refs[cfg.max_depth] = ref.color.numpy().astype(np.float64), ref.variance.numpy().astype(np.float64)
    ref, ref_var = refs[cfg.max_depth]
    r = trc.Renderer(scene, cfg.model_copy(update={"method": method, "seed": 100, "replicas": NSEQ}), animation=ORBIT)
    for _ in range(FRAMES):
        f = r.render_frame()
    # Reprojection found most pixels (restir_pt counts them, ReSTIR DI gives the fraction of hits)
    reused = (f.stats["di.temporal_reused"] if method == "restir_di"
              else f.stats["restir_pt.temporal_reused"] / (NSEQ * RES * RES))
    assert reused > 0.5, f.stats
    x = f.color.numpy().astype(np.float64)
    z = z_scores(x, ref, ref_var, 4)
    reject = holm_reject(p_values(z, NSEQ - 1), 1e-3)
    print(f"\n[{method} orthographic] image z {np.round(z[-1], 2)}, worst block |z| {np.nanmax(np.abs(z[:-1])):.2f}")
    assert float(ref.mean()) > 0.02 and not np.isinf(z).any() and np.isfinite(z).mean() > 0.5
    assert not reject.any(), f"{int(reject.sum())} of {z.size} block-channels differ: z = {np.round(z, 2)}"
    state_power_of_holm_test(x, ref, ref_var, z, NSEQ - 1, 1e-3, f"orthographic {method}",
                             emitted=emitted_image(posed, cfg), image_bar=IMAGE_BAR, reuse_bar=REUSE_BAR)
    assert r.camera.type == "orthographic"
