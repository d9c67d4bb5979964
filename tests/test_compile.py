"""RenderConfig.compile: the switch validates, ``off`` never compiles, ``auto`` switches at its frame,
and compiled stages (the bounce engine's, the hybrid shift's and ReSTIR DI's) give the eager images
to float rounding (integrators/compiled.py).

The tests that compile with inductor (``test_compiled_equals_eager``, restir_pt's
``test_compiled_shift_equals_eager``, restir_di's ``test_compiled_di_stages_equal_eager``, pt's vertex on a
multi-material scene with textured lights) cost inductor's C++ code generation of the stages on a cold cache
(minutes each). The multi-kind scenes' tests and the CV methods' run traced instead (``traced_only``: dynamo's
graphs, lowered as inductor lowers them, lane-split and run op by op), which checks what dynamo captures and
the lane split on the real graphs in a fraction of the time: the multi-material scene's test took 24 minutes
with inductor on a cold cache. The masked-dispatch tests (``test_masked_dispatch_*``) compile nothing and take
about a second.
"""
from __future__ import annotations

import dataclasses

import pytest
import torch

import torch_restcv as trc
from torch_restcv.integrators import compiled
from torch_restcv.scene.animation import Animation, dolly
from torch_restcv.shift import hybrid
from torch_restcv.testing.scenegen import generate_scene
from torch_restcv.testing.stages import fresh_stages, trace_only
from torch_restcv.tracing import bounce

W, H = 8, 6   # not 8x8: 64 lanes would equal the 64-entry BSDF tables and duck-size the first graph


@pytest.fixture(scope="module")
def box():
    return trc.scenes.cornell_box("diffuse", width=W, height=H)


def render(scene, frames: int, animation=None, **cfg):
    r = trc.Renderer(scene, trc.RenderConfig(aovs=[], **cfg), animation=animation)
    return r, [r.render_frame() for _ in range(frames)]


def moving_camera(scene, frames: int = 4) -> Animation:
    """A short dolly sideways: temporal reuse reprojects and shifts (no identity shift)."""
    o = scene.camera.to_world[:3, 3].tolist()
    return Animation(camera=dolly(start=o, end=[o[0] + 0.05 * frames, o[1], o[2]], frames=frames))


class _CallSpy:
    """Counts the calls of a stage attribute of a renderer's ``ctx.stages`` (and forwards them)."""

    def __init__(self, fn):
        self.fn, self.calls = fn, 0

    def __call__(self, *a, **k):
        self.calls += 1
        return self.fn(*a, **k)


def test_config_validates_compile():
    assert trc.RenderConfig().compile == "off"
    for mode in ("off", "on", "auto"):
        assert trc.RenderConfig(compile=mode).compile == mode
    with pytest.raises(trc.ConfigError, match=r"compile"):
        trc.RenderConfig(compile="yes")
    with pytest.raises(trc.ConfigError, match=r"job\.yaml: render\.compile"):
        trc.config.parse_config({"compile": 1}, "job.yaml", prefix="render.")
    # YAML 1.1 reads a bare on / off as a bool: `compile: on` in a job file means "on"
    import yaml

    assert trc.config.parse_config(yaml.safe_load("compile: on")).compile == "on"
    assert trc.config.parse_config(yaml.safe_load("compile: off")).compile == "off"
    with pytest.raises(ValueError, match="compile mode"):
        compiled.Stages("fast")


def _forbid_compile(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("torch.compile was called")
    monkeypatch.setattr(torch, "compile", refuse)
    monkeypatch.setattr(compiled, "_COMPILED", {})   # no compiled stage left from another test


@pytest.mark.parametrize("method", ["pt", "restir_pt"])
def test_off_and_early_auto_never_compile(box, monkeypatch, method):
    _forbid_compile(monkeypatch)
    for mode in ("off", "auto"):
        r, frames = render(box, 2, method=method, max_depth=3, compile=mode)
        assert r.ctx.stages.sample_bsdf is bounce.sample_bsdf     # the eager functions themselves
        for f in frames:
            assert "time.compile" not in f.stats
            if mode == "off":
                assert not any(k.startswith("compile.") for k in f.stats)
            else:
                assert f.stats["compile.on"] is False and f.stats["compile.graphs"] == 0


def test_auto_switches_at_its_frame(box, monkeypatch):
    """``auto`` runs eager frames until AUTO_AFTER_FRAMES, then the compiled stages (here a stand-in
    for torch.compile that records its calls and runs the function as is)."""
    calls = []

    def fake_compile(fn, **kwargs):
        assert kwargs["fullgraph"] is True

        def run(*a, **k):
            calls.append(fn.__name__)
            return fn(*a, **k)
        return run
    monkeypatch.setattr(torch, "compile", fake_compile)
    monkeypatch.setattr(compiled, "_COMPILED", {})
    monkeypatch.setattr(compiled, "AUTO_AFTER_FRAMES", 2)
    _, frames = render(box, 4, method="pt", max_depth=3, compile="auto")
    _, ref = render(box, 4, method="pt", max_depth=3)
    assert [f.stats["compile.on"] for f in frames] == [False, False, True, True]
    # compiled, pt's whole vertex is one stage (interaction to the next ray, NEE's shadow rays inside); pt shifts
    # nothing (the hybrid shift's stages, compiled.SHIFT_STAGES, are never called)
    assert set(calls) == set(compiled.PT_STAGES)
    for f, g in zip(frames, ref):   # the fused vertex run as is: the step-by-step body's arithmetic, bit for bit
        assert torch.equal(f.color, g.color)


@pytest.mark.parametrize("method,breaks", [("pt", ("radiance_vertex",)), ("pt", ("radiance_vertex", "sample_bsdf")),
                                           ("restir_pt", ("candidate_vertex",))])
def test_a_stage_dynamo_cannot_capture_runs_eager(box, monkeypatch, method, breaks):
    """A stage whose tracing fails (fullgraph: a graph break) falls back to eager for good, with a
    warning naming it, and the image is the eager one: pt's fused vertex, after which the engine runs its
    step-by-step stages (compiled), and one of those as well; the candidates' fused vertex likewise."""
    from torch._dynamo.exc import Unsupported

    def breaking_compile(fn, **kwargs):
        def run(*a, **k):
            if fn.__name__ in breaks:
                raise Unsupported("graph break (test)")
            return fn(*a, **k)
        return run
    monkeypatch.setattr(torch, "compile", breaking_compile)
    monkeypatch.setattr(compiled, "_COMPILED", {})
    with pytest.warns(UserWarning, match=f"'{breaks[-1]}' runs eager"):
        _, frames = render(box, 2, method=method, max_depth=3, compile="on")
    _, ref = render(box, 2, method=method, max_depth=3)
    assert frames[1].stats["compile.eager"] == sorted(breaks)
    for f, g in zip(frames, ref):
        assert torch.equal(f.color, g.color)


@pytest.mark.slow   # the real compile: 8 s with a warm inductor cache, 48 s cold (2 busy cores)
def test_compiled_equals_eager(box):
    """Real inductor compile: pt and restir_pt (its candidates and hybrid shift use the stages) agree
    with eager to float rounding; the first frame carries the compile time, the next compiles nothing."""
    for method in ("pt", "restir_pt"):
        _, eager = render(box, 3, method=method, max_depth=3, seed=3)
        _, comp = render(box, 3, method=method, max_depth=3, seed=3, compile="on")
        assert comp[0].stats["compile.eager"] == []
        if method == "pt":   # restir_pt reuses the graphs pt compiled: it may compile none
            assert comp[0].stats["compile.graphs"] > 0 and comp[0].stats["time.compile"] > 0
            assert comp[1].stats["compile.graphs"] == 0 and "time.compile" not in comp[1].stats
        # a stage compiles in the first frame that calls it (restir_pt's reconnection: its temporal
        # pass in frame 2), then never again
        assert comp[2].stats["compile.graphs"] == 0 and "time.compile" not in comp[2].stats
        for e, c in zip(eager, comp):
            assert float(e.color.amax()) > 0
            torch.testing.assert_close(c.color, e.color, rtol=1e-4, atol=1e-5 * float(e.color.mean()))


@pytest.mark.slow   # restir_pt's real compile: about 60 s on a cold inductor cache, restcv traced: 30 s
@pytest.mark.parametrize("method,backend", [("restir_pt", "inductor"), ("restcv", "traced")])
def test_compiled_shift_equals_eager(box, monkeypatch, method, backend):
    """ReSTIR PT and restcv with a moving camera (temporal and spatial shifts): the hybrid shift's
    reconnection and prefix replay run as their compiled stages (one graph each, with the occluded /
    intersect op inside; compile.eager empty), so does each vertex of the candidates (one graph,
    compiled.CANDIDATE_VERTEX_STAGES) and each spatial round's pair terms (compiled.PASS_STAGES: restcv's with
    its CV terms, its direct light's), and the frames equal eager to float rounding. restir_pt compiles with
    inductor; restcv, whose CV stages would add three minutes of inductor's code generation on a cold cache, is
    traced and lane-split (:func:`~torch_restcv.testing.stages.trace_only`)."""
    if backend == "traced":
        trace_only(monkeypatch)
    anim = moving_camera(box)
    _, eager = render(box, 4, animation=anim, method=method, max_depth=4, seed=3)
    r = trc.Renderer(box, trc.RenderConfig(aovs=[], method=method, max_depth=4, seed=3, compile="on"), animation=anim)
    spies = []
    for name in compiled.SHIFT_STAGES + compiled.CANDIDATE_VERTEX_STAGES + compiled.PASS_STAGES:
        assert isinstance(getattr(r.ctx.stages, name), compiled._CompiledStage)
        spies.append(_CallSpy(getattr(r.ctx.stages, name)))
        setattr(r.ctx.stages, name, spies[-1])
    # (the direct light's DI stages compile one graph per argument layout within the first frames of reuse)
    comp = [r.render_frame() for _ in range(4)]
    for spy in spies:
        assert spy.calls > 0 and spy.fn.fn is not spy.fn.eager       # called, and still compiled
    assert comp[-1].stats["compile.eager"] == [] and comp[-1].stats["compile.graphs"] == 0
    for e, c in zip(eager, comp):
        assert float(e.color.amax()) > 0
        torch.testing.assert_close(c.color, e.color, rtol=1e-4, atol=1e-5 * float(e.color.mean()))


def test_reconnect_stage_is_the_eager_function():
    """Eager stages hand out the hybrid shift's own reconnection (frames bit-identical to before)."""
    assert compiled.Stages("off").reconnect is hybrid._reconnect
    assert compiled.Stages("auto").reconnect is hybrid._reconnect


#: One material of every BSDF kind of the registry (untextured: the texture lookups still select lanes
#: with ``nonzero``), GGX and Beckmann, visible-normal and D cos sampling, anisotropic.
EVERY_KIND = {
    "diffuse": {"type": "diffuse", "reflectance": [0.6, 0.5, 0.4]},
    "roughconductor": {"type": "roughconductor", "distribution": "beckmann", "alpha": 0.3, "material": "Au",
                       "sample_visible": False},
    "roughconductor_ggx": {"type": "roughconductor", "distribution": "ggx", "alpha_u": 0.1, "alpha_v": 0.4},
    "conductor": {"type": "conductor", "material": "Cu"},
    "roughplastic": {"type": "roughplastic", "distribution": "ggx", "alpha": 0.15, "diffuse_reflectance": [0.7, 0.5, 0.2]},
    "plastic": {"type": "plastic", "diffuse_reflectance": [0.2, 0.3, 0.7], "nonlinear": True},
    "dielectric": {"type": "dielectric", "int_ior": 1.5},
    "roughdielectric": {"type": "roughdielectric", "distribution": "beckmann", "alpha": 0.2, "sample_visible": False},
    "thindielectric": {"type": "thindielectric", "int_ior": 1.6},
    "null": {"type": "null"},
    "pplastic": {"type": "pplastic", "alpha": 0.2, "diffuse_reflectance": [0.3, 0.6, 0.2]},
    "principled": {"type": "principled", "base_color": [0.8, 0.6, 0.3], "metallic": 0.6, "roughness": 0.35,
                   "spec_trans": 0.3, "clearcoat": 0.5},
}


def _every_kind_table():
    from torch_restcv.materials import MaterialTable, registry

    table = MaterialTable(list(EVERY_KIND.values()), names=list(EVERY_KIND))
    assert table.kinds == {s.code for s in registry.specs()}   # every registered kind
    return table


def test_masked_dispatch_equals_the_index_dispatch():
    """The masked kind dispatch (every kind of the table on all lanes, picked with where; what a traced
    stage runs), taken eagerly with ``masked_dispatch``, gives the index dispatch's eval / pdf, samples
    and albedo bit for bit, and its gradients are finite where the index dispatch's are (the kernels of
    the other kinds see benign parameters on a lane, no NaN comes through the where)."""
    from torch_restcv.materials import surface

    table = _every_kind_table()
    g = torch.Generator().manual_seed(5)
    n = 600
    mid = torch.randint(-1, len(EVERY_KIND), (n,), generator=g)   # -1: NONE lanes
    wo = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    wi = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    u1, u2 = torch.rand(n, generator=g), torch.rand(n, 2, generator=g)
    results = []
    for masked in (False, True):
        calls = []
        with surface.masked_dispatch(masked):
            bsdf = table.gather(mid)
            benign = bsdf._benign
            bsdf._benign = lambda m: calls.append(1) or benign(m)
            wo_g, wi_g = wo.clone().requires_grad_(), wi.clone().requires_grad_()
            f, pdf = bsdf.eval_pdf(wo_g, wi_g)
            (f.sum() + pdf.sum()).backward()
            bs = bsdf.sample(wo, u1, u2)
            results.append((f.detach(), pdf.detach(), bs.wi, bs.weight, bs.pdf, bs.delta, bs.lobe, bs.eta, bs.valid,
                            bsdf.albedo(wo), bsdf.roughness(), wo_g.grad, wi_g.grad))
        assert bool(calls) == masked   # the masked path ran (and only when asked)
    for a, b in zip(*results[:2]):
        assert torch.equal(a[torch.isfinite(a)], b[torch.isfinite(a)]) if a.is_floating_point() else torch.equal(a, b)
    assert torch.equal(torch.isfinite(results[0][-1]), torch.isfinite(results[1][-1]))
    assert torch.equal(torch.isfinite(results[0][-2]), torch.isfinite(results[1][-2]))


def test_masked_dispatch_only_for_multi_kind_tables():
    """A single-kind table's batches keep their static kind (today's path), masked mode or not."""
    from torch_restcv.materials import surface

    with surface.masked_dispatch():
        bsdf = trc.materials.MaterialTable([EVERY_KIND["diffuse"]]).gather(torch.zeros(4, dtype=torch.int64))
        assert bsdf._scene_kinds == (1,)
        two = trc.materials.MaterialTable([EVERY_KIND["diffuse"], EVERY_KIND["conductor"]]).gather(
            torch.tensor([0, 1, 0, -1]))
        assert [s.name for s in two._masked_kinds()] == ["DIFFUSE", "CONDUCTOR"]
    assert two._masked_kinds() is None   # eager: the index dispatch


def _spy_stages(r):
    """Wrap every compiled stage of renderer ``r`` in a :class:`_CallSpy`; returns them by name."""
    spies = {}
    for name in dict.fromkeys(compiled.STAGES + compiled._QUERY + compiled.DI_STAGES + compiled.CANDIDATE_STAGES
                              + compiled.PASS_STAGES):
        stage = getattr(r.ctx.stages, name)
        assert isinstance(stage, compiled._CompiledStage)
        spies[name] = _CallSpy(stage)
        setattr(r.ctx.stages, name, spies[name])
    return spies


def _assert_bsdf_stages_compiled(spies, names):
    for name in names:
        assert spies[name].calls > 0, name
        assert spies[name].fn.fn is not spies[name].fn.eager, f"{name} runs eager"


@pytest.mark.slow
def test_compiled_multi_material_scene(tmp_path, traced_only):
    """A random multi-material scene (conductor, plastic, roughplastic, roughconductor, diffuse; every
    kind of light, a textured emitter among them; a moving camera and a moving light): with compile on (traced and
    lane-split, :func:`~torch_restcv.testing.stages.trace_only`),
    ``interaction`` (the emission texture lookup, masked when traced) and the stages that evaluate or sample BSDFs
    (``sample_emitter_visible``, ``sample_bsdf``, the shift's ``reconnect`` and ``replay_vertex``) are
    compiled, not eager (the masked kind dispatch), and pt, restir_pt and restcv equal eager to float
    rounding."""
    rs = generate_scene(1, tmp_path, width=12, height=10, motion=True, frames=6, lights="all")
    scene = trc.load_scene(str(rs.xml))
    for method in ("pt", "restir_pt", "restcv"):
        cfg = dict(aovs=[], method=method, max_depth=rs.max_depth, seed=3)
        _, eager = render(scene, 3, animation=rs.animation, **{k: v for k, v in cfg.items() if k != "aovs"})
        r = trc.Renderer(scene, trc.RenderConfig(compile="on", **cfg), animation=rs.animation)
        spies = _spy_stages(r)
        comp = [r.render_frame() for _ in range(3)]
        assert all(c.stats["compile.eager"] == [] for c in comp)
        bsdf_stages = ["interaction", "sample_emitter_visible", "sample_bsdf"] + (
            list(compiled.SHIFT_STAGES + compiled.DI_STAGES + compiled.CANDIDATE_STAGES) if method != "pt" else [])
        _assert_bsdf_stages_compiled(spies, bsdf_stages)
        for e, c in zip(eager, comp):
            assert float(e.color.amax()) > 0
            torch.testing.assert_close(c.color, e.color, rtol=1e-4, atol=1e-5 * float(e.color.mean()))


@pytest.mark.parametrize("lights,backend", [pytest.param("textured", "inductor", marks=pytest.mark.slow),
                                            ("environment", "traced")])
def test_pt_vertex_is_one_graph_on_a_multi_material_scene(tmp_path, monkeypatch, lights, backend):
    """pt compiled: each vertex of the wavefront is the one ``radiance_vertex`` graph (interaction, emitter hit,
    shading with the masked kind dispatch, NEE with its shadow rays, BSDF sampling, roulette and the next ray),
    on a random multi-material scene with textured area lights, or with an environment map (NEE samples it, the
    misses between the graphs see it; no delta lights: their NEE stays step by step); none of the step-by-step stages runs, nothing falls back, and the image equals eager to
    float rounding. It fails if the fused stage breaks a graph (an eager fallback with a warning), if the engine
    leaves it unused, or if its arithmetic departs from the engine's body. With textured lights, inductor's
    code of the multi-kind graph (the masked dispatch and the lane split: about 90 s on a cold cache); with the
    environment, the traced graph (:func:`~torch_restcv.testing.stages.trace_only`)."""
    if backend == "traced":
        trace_only(monkeypatch)
    else:
        fresh_stages(monkeypatch)
    rs = generate_scene(2, tmp_path, width=12, height=10, max_depth=5, lights=lights)
    scene = trc.load_scene(str(rs.xml))
    cfg = dict(aovs=[], method="pt", max_depth=rs.max_depth, seed=5, spp=2)
    _, eager = render(scene, 2, **{k: v for k, v in cfg.items() if k != "aovs"})
    r = trc.Renderer(scene, trc.RenderConfig(compile="on", **cfg))
    assert len(r.features.material_types) > 1 and r.features.num_delta_lights == 0
    spies = _spy_stages(r)
    comp = [r.render_frame() for _ in range(2)]
    assert all(c.stats["compile.eager"] == [] for c in comp)
    _assert_bsdf_stages_compiled(spies, list(compiled.PT_STAGES))
    assert all(spies[name].calls == 0 for name in ("interaction", "sample_emitter_visible", "sample_bsdf"))
    for e, c in zip(eager, comp):
        assert float(e.color.amax()) > 0
        torch.testing.assert_close(c.color, e.color, rtol=1e-4, atol=1e-5 * float(e.color.mean()))


@pytest.fixture
def traced_only(monkeypatch):
    """The stages traced by dynamo as with ``compile: on``, lowered to aten as inductor lowers them, split by the
    lane split and run op by op (:func:`~torch_restcv.testing.stages.trace_only`): what a test of graph capture and
    of the pass on real stage graphs needs, without inductor's C++ code generation of large multi-kind graphs (the
    multi-material scene's three methods took 24 minutes on a cold cache, 2 busy cores; traced, about 3). The
    inductor numerics are the other tests' (the same stages on the Cornell box, pt's vertex on a multi-material
    scene)."""
    trace_only(monkeypatch)


@pytest.mark.slow
def test_compiled_every_bsdf_kind_in_one_scene(tmp_path, traced_only):
    """Every BSDF kind of the registry on spheres in one scene (:data:`EVERY_KIND`), an area light and a
    moving camera: the BSDF stages compile (one graph with all kinds) and restir_pt equals eager to float
    rounding."""
    from torch_restcv.testing.scenegen import plugin_xml
    import xml.etree.ElementTree as ET
    from torch_restcv.testing.scenes import area_light, scene_xml

    spheres = []
    for i, d in enumerate(EVERY_KIND.values()):
        x, z = -1.25 + 0.5 * (i % 6), -0.3 + 0.6 * (i // 6)
        bsdf = ET.tostring(plugin_xml("bsdf", d), encoding="unicode")
        spheres.append(f'<shape type="sphere"><point name="center" x="{x}" y="0.25" z="{z}"/>'
                       f'<float name="radius" value="0.22"/>{bsdf}</shape>')
    scene = trc.load_scene(str(scene_xml(tmp_path, area_light(4), obj="".join(spheres))))
    anim = moving_camera(scene)
    for method in ("restir_pt",):   # its candidates' vertices are graphs with the BSDFs inside, its shifts the shift stages
        # (the direct light in the path reservoir: ReSTIR DI's stages, traced with every kind, would add half to
        # the test's time, 141 s instead of 96 s; test_compiled_multi_material_scene compiles them on a
        # multi-kind scene)
        cfg = dict(method=method, max_depth=5, seed=3, width=12, height=10, pt_reuse={"direct": "reservoir"})
        _, eager = render(scene, 3, animation=anim, **cfg)
        r = trc.Renderer(scene, trc.RenderConfig(aovs=[], compile="on", **cfg), animation=anim)
        spies = _spy_stages(r)
        comp = [r.render_frame() for _ in range(3)]
        assert all(c.stats["compile.eager"] == [] for c in comp)
        # (no delta light: each candidate vertex is the one candidate_vertex graph, shading and NEE inside)
        _assert_bsdf_stages_compiled(spies, compiled.SHIFT_STAGES + compiled.CANDIDATE_VERTEX_STAGES)
        for e, c in zip(eager, comp):
            assert float(e.color.amax()) > 0
            torch.testing.assert_close(c.color, e.color, rtol=1e-4, atol=1e-5 * float(e.color.mean()))


@pytest.mark.slow
def test_compiled_shift_environment_and_delta_ends(tmp_path, traced_only):
    """The reconnection graph's environment (p_env > 0: far point, envmap radiance) and delta-light
    (``ctx.delta_lights.connect``) branches: a diffuse scene under a sky, an area light, a point and a
    directional light, a moving camera; compiled (nothing left eager) equals eager to float rounding."""
    from torch_restcv.testing.scenes import DELTA_LIGHTS, ENVMAP, SPHERE, area_light, scene_xml, sky, write_sky

    write_sky(tmp_path / "sky.exr", sky())
    lights = ENVMAP.format(scale=0.5, angle=35) + area_light(4) + DELTA_LIGHTS["point"] + DELTA_LIGHTS["directional"]
    scene = trc.load_scene(str(scene_xml(tmp_path, lights, "a.xml", obj=SPHERE)))
    anim = moving_camera(scene)
    cfg = dict(method="restir_pt", max_depth=4, seed=3, width=12, height=10)
    _, eager = render(scene, 3, animation=anim, **cfg)
    r = trc.Renderer(scene, trc.RenderConfig(aovs=[], compile="on", **cfg), animation=anim)
    spies = _spy_stages(r)
    comp = [r.render_frame() for _ in range(3)]
    assert all(c.stats["compile.eager"] == [] for c in comp)
    # ReSTIR DI's direct light: environment and delta-light samples through the compiled DI stages
    _assert_bsdf_stages_compiled(spies, compiled.DI_STAGES + compiled.CANDIDATE_STAGES)
    for e, c in zip(eager, comp):
        assert float(e.color.amax()) > 0
        torch.testing.assert_close(c.color, e.color, rtol=1e-4, atol=1e-5 * float(e.color.mean()))


#: The candidate options that change the candidate stages' graphs (where the n <= 2 events go, candidate
#: roulette, the rc rule); ``direct: restir_di``: the candidates leave n <= 2 to ReSTIR DI, as restcv's default.
CANDIDATE_OPTIONS = ({"direct": "reservoir", "candidate_rr": True},
                     {"direct": "unresampled", "reconnection": "roughness"},
                     {"direct": "restir_di", "candidate_rr": True, "reconnection": "roughness"})


@pytest.mark.slow
@pytest.mark.parametrize("delta", [True, False], ids=["delta_lights", "fused_vertex"])
def test_compiled_candidate_stages_every_option(tmp_path, traced_only, delta):
    """The candidate recorder's stages under every option that changes their graph (:data:`CANDIDATE_OPTIONS`),
    on a scene with an environment and an area light (emitter hits, area and environment NEE, escapes):
    with point / directional lights too (``delta``: delta NEE, which keeps the step-by-step stages
    ``candidate_events`` and ``candidate_scatter``), or without them (each vertex the one ``candidate_vertex``
    graph, none of the step-by-step stages called). Traced whole (nothing left eager), called, and the frames
    equal eager to float rounding. One test for the three settings, so that the stages they share are traced
    once."""
    from torch_restcv.testing.scenes import DELTA_LIGHTS, ENVMAP, SPHERE, area_light, scene_xml, sky, write_sky

    write_sky(tmp_path / "sky.exr", sky())
    lights = ENVMAP.format(scale=0.5, angle=35) + area_light(4)
    if delta:
        lights += DELTA_LIGHTS["point"] + DELTA_LIGHTS["directional"]
    scene = trc.load_scene(str(scene_xml(tmp_path, lights, "a.xml", obj=SPHERE)))
    used = compiled.CANDIDATE_STAGES if delta else compiled.CANDIDATE_VERTEX_STAGES
    unused = compiled.CANDIDATE_VERTEX_STAGES if delta else compiled.CANDIDATE_STAGES
    for pt_reuse in CANDIDATE_OPTIONS:
        cfg = dict(method="restir_pt", max_depth=5, rr_depth=2, seed=3, width=12, height=10, pt_reuse=pt_reuse)
        _, eager = render(scene, 2, **cfg)
        r = trc.Renderer(scene, trc.RenderConfig(aovs=[], compile="on", **cfg))
        spies = _spy_stages(r)
        comp = [r.render_frame() for _ in range(2)]
        assert all(c.stats["compile.eager"] == [] for c in comp), pt_reuse
        _assert_bsdf_stages_compiled(spies, used)
        assert all(spies[name].calls == 0 for name in unused), pt_reuse
        for e, c in zip(eager, comp):
            assert float(e.color.amax()) > 0
            torch.testing.assert_close(c.color, e.color, rtol=1e-4, atol=1e-5 * float(e.color.mean()))


@pytest.mark.slow   # restir_di's real inductor compile: about 130 s on a cold cache (2 busy cores)
@pytest.mark.parametrize("method,backend", [("restir_di", "inductor"), ("restcv_di", "traced")])
def test_compiled_di_stages_equal_eager(box, monkeypatch, method, backend):
    """ReSTIR DI with a moving camera: its light candidates, evaluations and the reuse passes' cross
    evaluations with their shadow rays run as the compiled DI stages (one graph each, nothing left eager)
    and the frames equal eager to float rounding. restir_di compiles with inductor; restcv_di (the same stages
    with the CV integrand, 180 s more on a cold cache) is traced and lane-split (:func:`~torch_restcv.testing.stages.trace_only`)."""
    if backend == "traced":
        trace_only(monkeypatch)
    torch._dynamo.reset()   # dynamo's recompile limit per function counts the graphs earlier tests traced
    anim = moving_camera(box)
    _, eager = render(box, 4, animation=anim, method=method, seed=3)
    r = trc.Renderer(box, trc.RenderConfig(aovs=[], method=method, seed=3, compile="on"), animation=anim)
    spies = _spy_stages(r)
    comp = [r.render_frame() for _ in range(4)]
    _assert_bsdf_stages_compiled(spies, compiled.DI_STAGES + ("light_pair_terms",))   # (its CV terms in restcv_di)
    # (a stage compiles one graph per argument layout it meets, all within the first frames of reuse)
    assert comp[-1].stats["compile.eager"] == [] and comp[-1].stats["compile.graphs"] == 0
    for e, c in zip(eager, comp):
        assert float(e.color.amax()) > 0
        torch.testing.assert_close(c.color, e.color, rtol=1e-4, atol=1e-5 * float(e.color.mean()))


@pytest.mark.parametrize("method,di", [("restir_di", {}), ("restcv_di", {}), ("restcv", {}),
                                       ("restir_di", {"pattern": "reciprocal"})])
def test_di_cross_evaluations_gathered_in_the_graph_give_eager_bits(tmp_path, monkeypatch, method, di):
    """Run as is (a stand-in compile that returns the function), the compiled DI stages, with the reuse passes'
    cross evaluations gathering their rows inside ``di_evaluate_rows``, give the bits of eager's evaluation of
    rows gathered packed: a generated scene with every kind of light (an environment, area, point and
    spot lights), moving shapes (the temporal pass's last-frame scene) and a moving camera, for ReSTIR DI, its CV
    (temporal and spatial merges), restcv's DI and the reciprocal pattern."""
    rs = generate_scene(3, tmp_path, width=12, height=10, motion=True, frames=4, lights="all")
    scene = trc.load_scene(str(rs.xml))
    cfg = dict(method=method, max_depth=3, seed=3, di=di)
    _, ref = render(scene, 4, animation=rs.animation, **cfg)
    monkeypatch.setattr(torch, "compile", lambda fn, **kwargs: fn)
    monkeypatch.setattr(compiled, "_COMPILED", {})
    r = trc.Renderer(scene, trc.RenderConfig(aovs=[], compile="on", **cfg), animation=rs.animation)
    spy = _CallSpy(r.ctx.stages.di_evaluate_rows)
    r.ctx.stages.di_evaluate_rows = spy
    frames = [r.render_frame() for _ in range(4)]
    assert spy.calls >= 3 * 2   # the spatial pass from frame 1, the temporal pass's two directions from frame 2
    assert frames[-1].stats["di.temporal_reused"] > 0 and frames[-1].stats["di.spatial_shifts"] > 0
    for f, g in zip(frames, ref):
        assert float(g.color.amax()) > 0
        assert torch.equal(f.color, g.color)


@pytest.mark.parametrize("seed,lights,method", [(2, "all", "restcv_di"), (1, "area", "restir_di"), (6, "all", "restcv")])
def test_di_initial_pass_as_one_masked_graph_gives_eager_bits(tmp_path, monkeypatch, seed, lights, method):
    """Run as is (a stand-in compile), ReSTIR DI's initial pass as the one fixed-shape stage ``di_initial`` (every
    row, those without a non-delta lobe and the misses masked, the BSDF candidate's ray through the ``intersect``
    op) gives the bits of eager's pass over the compacted live rows: generated scenes with delta BSDFs on 7 to 85
    of 120 pixels and misses, every kind of light or area lights alone, moving shapes and camera (the later frames'
    temporal and spatial passes read the masked rows' reservoirs)."""
    from torch_restcv.integrators.di.shading import DIShading
    from torch_restcv.scene.camera import film_position, generate_rays

    rs = generate_scene(seed, tmp_path, width=12, height=10, motion=True, frames=3, lights=lights)
    scene = trc.load_scene(str(rs.xml))
    cfg = dict(method=method, max_depth=3, seed=3, width=12, height=10)
    eager = trc.Renderer(scene, trc.RenderConfig(aovs=[], **cfg), animation=rs.animation)
    monkeypatch.setattr(torch, "compile", lambda fn, **kwargs: fn)
    monkeypatch.setattr(compiled, "_COMPILED", {})
    r = trc.Renderer(scene, trc.RenderConfig(aovs=[], compile="on", **cfg), animation=rs.animation)
    o, d = generate_rays(r.camera, film_position(torch.arange(120), 12, 10, 0.5), 12, 10)
    surf = DIShading.from_hits(r.ctx, r.ctx.intersector.intersect(o, d), o, d)
    assert bool((surf.valid & ~surf.smooth).any()) and bool(surf.smooth.any())   # masked rows and live ones
    spy = _CallSpy(r.ctx.stages.di_initial)
    r.ctx.stages.di_initial = spy
    for _ in range(3):
        f, g = r.render_frame(), eager.render_frame()
        assert float(g.color.amax()) > 0
        assert torch.equal(f.color, g.color)
        assert f.stats["nonfinite"] == g.stats["nonfinite"]
        a, b = r._di_state.reservoir, eager._di_state.reservoir   # the kept reservoirs, samples included
        assert all(torch.equal(getattr(a, k), getattr(b, k)) for k in ("W", "M", "F", "p_hat", "w_sum"))
        assert a.y.keys() == b.y.keys() and all(torch.equal(a.y[k], b.y[k]) for k in a.y)
    assert spy.calls == 3


@pytest.mark.parametrize("method,reuse", [("restir_pt", {}), ("restcv", {"pattern": "reciprocal"}), ("decoupled", {}),
                                          ("const_ratio", {"spatial_update_rounds": 2}), ("stcv", {}),
                                          ("restcv", {"duplication_map": True, "duplication_mode": "roulette"}),
                                          ("restir_di", {"pattern": "reciprocal"}), ("restcv_di", {})])
def test_reuse_pass_terms_as_graphs_give_eager_bits(tmp_path, monkeypatch, method, reuse):
    """Run through a stand-in compile, the reuse passes' own arithmetic as the stages of ``compiled.PASS_STAGES``
    gives eager's bits: a spatial round's pair terms (the pairwise MIS and resampling weights and the CV modes'
    merge terms); ReSTIR DI's streaming of the round's candidates over every pixel, where eager streams the pairs'
    rows; the temporal pass's Talbot weights, pick, W and CV update. A generated scene with every kind of
    light and moving shapes, each CV mode of the paths (its ratios, Decoupled's lone estimate, STCV's kept
    samples, the update rounds' links, the history roulette of the duplication map), ReSTIR DI with and without
    its CV, and the reciprocal pattern; the guards' counts agree."""
    rs = generate_scene(4, tmp_path, width=12, height=10, motion=True, frames=3, lights="all")
    scene = trc.load_scene(str(rs.xml))
    key = "di" if method.endswith("_di") else "pt_reuse"
    cfg = dict(method=method, max_depth=3, seed=5, width=12, height=10, **{key: reuse})
    eager = trc.Renderer(scene, trc.RenderConfig(aovs=[], **cfg), animation=rs.animation)
    # A new function object as the pass stages' stand-in: their calls take the compiled stages' path (fresh
    # contiguous arguments, the lanes marked), the other stages stay eager.
    own = {compiled._own()[name] for name in compiled.PASS_STAGES}
    monkeypatch.setattr(torch, "compile", lambda fn, **kwargs: (lambda *a, **k: fn(*a, **k)) if fn in own else fn)
    monkeypatch.setattr(compiled, "_COMPILED", {})
    r = trc.Renderer(scene, trc.RenderConfig(aovs=[], compile="on", **cfg), animation=rs.animation)
    spies = {name: _CallSpy(getattr(r.ctx.stages, name)) for name in compiled.PASS_STAGES}
    for name, spy in spies.items():
        assert isinstance(spy.fn, compiled._CompiledStage) and spy.fn.fn is not spy.fn.eager
        setattr(r.ctx.stages, name, spy)
    for _ in range(3):
        f, g = r.render_frame(), eager.render_frame()
        assert float(g.color.amax()) > 0
        assert torch.equal(f.color, g.color)
        assert f.stats["nonfinite"] == g.stats["nonfinite"]
    # a spatial round every frame, a temporal pass from the second; the path methods' direct light is ReSTIR DI's
    assert spies["light_pair_terms"].calls >= 3 and spies["light_temporal_terms"].calls >= 2
    assert spies["light_spatial_pick"].calls == 3
    paths = key == "pt_reuse"
    assert spies["path_pair_terms"].calls == (3 if paths else 0)
    assert spies["path_temporal_terms"].calls == (2 if paths else 0)


@pytest.mark.parametrize("seed,method,reuse", [(1, "restir_pt", {}), (5, "restcv", {"reconnection": "roughness"}),
                                               (6, "restcv", {"shift": "random_replay"})])
def test_replay_end_as_one_graph_gives_eager_bits(tmp_path, monkeypatch, seed, method, reuse):
    """Run as is (a stand-in compile), the end of a path the hybrid shift replays to its last vertex as the stage
    ``replay_end`` (interaction, shading, the emitter hit, NEE to area and delta lights and the environment, with
    the shadow rays through the ``occluded`` op on the intersector's id) gives the bits of eager's end with its
    host-side shadow rays: generated scenes with every kind of light and material, moving shapes, both rc rules and
    random replay."""
    rs = generate_scene(seed, tmp_path, width=12, height=10, motion=True, frames=3, lights="all")
    scene = trc.load_scene(str(rs.xml))
    cfg = dict(method=method, max_depth=4, seed=2, width=12, height=10, pt_reuse=reuse)
    eager = trc.Renderer(scene, trc.RenderConfig(aovs=[], **cfg), animation=rs.animation)
    # The stand-in of replay_end's compile is a new function object, so that the stage takes its compiled path
    # (the plain bounce functions, the occluded op on the intersector's id); the other stages stay eager.
    ids = []

    def stand_in(fn, **kwargs):
        if fn is not hybrid._replay_end:
            return fn
        return lambda *a, **k: ids.append(k["scene_id"]) or fn(*a, **k)

    monkeypatch.setattr(torch, "compile", stand_in)
    monkeypatch.setattr(compiled, "_COMPILED", {})
    r = trc.Renderer(scene, trc.RenderConfig(aovs=[], compile="on", **cfg), animation=rs.animation)
    stage, lanes = r.ctx.stages.replay_end, []
    r.ctx.stages.replay_end = lambda *a, **k: lanes.append(a[2].shape[0]) or stage(*a, **k)
    for _ in range(3):
        f, g = r.render_frame(), eager.render_frame()
        assert float(g.color.amax()) > 0
        assert torch.equal(f.color, g.color)
        assert f.stats["nonfinite"] == g.stats["nonfinite"]
    # Its compiled path at every call of 2 lanes or more (a single lane runs eager): this frame's intersector, or
    # last frame's (the temporal shifts of moving shapes).
    assert len(ids) == sum(n >= 2 for n in lanes) >= 2 and all(isinstance(i, int) for i in ids)


def test_merge_terms_drop_exactly_the_non_finite_pairs():
    """:func:`~torch_restcv.integrators.passes.merge_terms` on random pairs with NaN / Inf planted in F_j, in D̂ and
    in the weight: a pair is dropped (term, den and D̂ all -0.0) iff its weighted term or D̂ holds a non-finite
    value, its count is the dropped pairs', and :meth:`CVMerge.add` equals :meth:`CVMerge.add_terms` of those
    terms, so that the sums of the kept pairs are unchanged by the dropped ones, signed zeros included."""
    from torch_restcv.integrators.passes import CVMerge, merge_terms

    g = torch.Generator().manual_seed(7)
    V, P = 400, 37
    F_j, D, w = torch.randn(V, 3, generator=g), torch.randn(V, 3, generator=g), torch.rand(V, generator=g)
    r = torch.rand(V, 3, generator=g) * 2
    bad_F, bad_D, bad_w = (torch.rand(V, generator=g) < 0.1 for _ in range(3))
    F_j[bad_F, 1] = float("nan")
    D[bad_D, 2] = float("inf")
    w[bad_w] = float("inf")
    idx = torch.randint(0, P, (V,), generator=g)
    for weight in (None, w):
        expect_bad = bad_F | bad_D | (bad_w if weight is not None else torch.zeros_like(bad_w))
        term, den, D_kept, good, bad = merge_terms(F_j, D, weight, r)
        assert torch.equal(good, ~expect_bad) and int(bad) == int(expect_bad.sum()) > 0
        for t in (term, D_kept):
            assert torch.equal(t[expect_bad], torch.full_like(t[expect_bad], -0.0))
            assert bool(torch.signbit(t[expect_bad]).all()) and bool(torch.isfinite(t).all())
        assert bool(torch.signbit(den[expect_bad]).all()) and bool((den[expect_bad] == 0).all())
        ref = r * F_j + D if weight is None else w[:, None] * (r * F_j + D)
        assert torch.equal(term[good], ref[good]) and torch.equal(D_kept[good], D[good])
        a = CVMerge(P, "cpu", links=True, weighted=weight is not None)
        b = CVMerge(P, "cpu", links=True, weighted=weight is not None)
        a.add(idx, idx, F_j, D, weight, r)
        b.add_terms(idx, idx, term, den, D_kept, good, bad=bad)
        assert torch.equal(a.num, b.num) and torch.equal(a.den, b.den) and torch.equal(a.D_sum, b.D_sum)
        kept = CVMerge(P, "cpu", links=True, weighted=weight is not None)   # only the kept pairs, no -0.0 added
        kept.add(idx[good], idx[good], F_j[good], D[good], None if weight is None else weight[good], r[good])
        assert torch.equal(a.num, kept.num) and torch.equal(a.den, kept.den)


def test_masked_di_visibility_equals_the_compacted_one(tmp_path):
    """DI's fixed-shape visibility (an intersector id: every row in the batch, the others masked; what the
    compiled stage traces) answers exactly as the compacted eager one, for area-light points, environment
    directions and point / directional lights, on random rows."""
    from torch_restcv.integrators.di.shading import DIShading, evaluate, visibility
    from torch_restcv.integrators.restir_di import ReSTIRDI
    from torch_restcv.testing.scenes import DELTA_LIGHTS, ENVMAP, SPHERE, area_light, scene_xml, sky, write_sky

    write_sky(tmp_path / "sky.exr", sky())
    lights = ENVMAP.format(scale=0.5, angle=35) + area_light(4) + DELTA_LIGHTS["point"] + DELTA_LIGHTS["directional"]
    scene = trc.load_scene(str(scene_xml(tmp_path, lights, "a.xml", obj=SPHERE)))
    r = trc.Renderer(scene, trc.RenderConfig(aovs=[], method="restir_di", width=24, height=20, seed=1))
    ctx, cam = r.ctx, r.camera
    integ = r.integrator
    assert isinstance(integ, ReSTIRDI) and integ._far
    from torch_restcv.scene.camera import film_position, generate_rays

    n = 24 * 20
    o, d = generate_rays(cam, film_position(torch.arange(n), 24, 20, 0.5), 24, 20)
    surf = DIShading.from_hits(ctx, ctx.intersector.intersect(o, d), o, d)
    g = torch.Generator().manual_seed(0)
    y, _ = integ._sample_lights(torch.rand(n, 3, generator=g))
    ev = evaluate(surf, y, integ.lights, integ.target, need_g=False)
    need = (torch.rand(n, generator=g) < 0.7) & ev.ok
    kinds = {"env": ev.env, "delta": ev.delta, "far": ev.far, "area": ~ev.env & ~ev.delta}
    assert all(bool((need & k).any()) for k in kinds.values()), {k: int((need & v).sum()) for k, v in kinds.items()}
    eager = visibility(ctx.intersector, surf, ev, need, directions=True)
    masked = visibility(ctx.intersector.id, surf, ev, need, directions=True)
    assert torch.equal(eager, masked)
    assert bool(eager.any()) and not bool(eager[~need].any())
    assert torch.equal(visibility(ctx.intersector, surf, ev, need & kinds["area"]),
                       visibility(ctx.intersector.id, surf, ev, need & kinds["area"]))


def test_lane_marking_skips_shared_tables_and_the_context():
    """Only lane axes are marked dynamic: a BSDF batch's shared ``tables`` and the render context's tensors are
    not, even when their size equals the lane count. (The mark stays on the tensor object: a shared table
    marked once made every stage compiled before recompile, 5 extra graphs in the every-kind scene's second
    frame.)"""
    n = 7
    box = trc.scenes.cornell_box("diffuse", width=W, height=H)
    r = trc.Renderer(box, trc.RenderConfig(aovs=[], method="pt"))
    bsdf = r.ctx.materials.gather(torch.zeros(n, dtype=torch.int64))
    bsdf = dataclasses.replace(bsdf, tables=torch.zeros(n, 4))   # a table that happens to have n rows
    ctx_table = torch.zeros(n, 3)
    r.ctx.env_radiance = ctx_table
    lanes = torch.zeros(n)
    compiled._mark_lanes((r.ctx, bsdf, lanes), n)
    assert getattr(lanes, "_dynamo_weak_dynamic_indices", None) == {0}
    assert getattr(bsdf.kind, "_dynamo_weak_dynamic_indices", None) == {0}
    assert not hasattr(bsdf.tables, "_dynamo_weak_dynamic_indices")
    assert not hasattr(ctx_table, "_dynamo_weak_dynamic_indices")


def _axpy(x, y, scale: float = 2.0):
    """A one-line stage for the settled-path test (lanes: the leading axis of x and y)."""
    return x * scale + y


def test_settled_stages_run_unmarked_and_a_new_graph_is_still_dynamic(monkeypatch):
    """Once a frame compiled nothing (``Stages.settled``) a stage runs its cached graph without marking lanes,
    for every lane count (the graph's lane axis is dynamic); a call that needs a new graph (here a new dtype)
    is not compiled unmarked (that would be a graph static in N) but rerun on the marked path: its graph too
    serves every lane count, and the stages are unsettled until a frame compiles nothing again."""
    monkeypatch.setitem(compiled._own(), "_test_axpy", _axpy)
    monkeypatch.setattr(compiled, "BACKEND", "aot_eager")   # what dynamo captures is the point, not inductor's code
    monkeypatch.setitem(compiled._COMPILED, "_test_axpy", None)   # (so that teardown removes the entry made below)
    del compiled._COMPILED["_test_axpy"]
    marks = []
    orig_mark = compiled._mark_lanes
    monkeypatch.setattr(compiled, "_mark_lanes", lambda obj, n, depth=0: (marks.append(n), orig_mark(obj, n, depth)))
    owner = compiled.Stages("off")
    owner.on = True
    stage = compiled._CompiledStage(owner, "_test_axpy")
    compiled._CompileClock.install()
    n0 = compiled._CompileClock.count

    def call(n, dtype=torch.float32):
        x, y = torch.arange(n, dtype=dtype), torch.ones(n, dtype=dtype)
        out = stage(x, y)
        assert torch.equal(out, x * 2.0 + y)

    call(10)
    assert compiled._CompileClock.count - n0 == 1 and len(marks) == 2
    owner.settled = True
    for n in (17, 5, 300):                       # the cached dynamic graph, no marks, no compile
        call(n)
    assert compiled._CompileClock.count - n0 == 1 and len(marks) == 2 and owner.settled
    call(12, torch.float64)                      # a new graph: rerun marked, the stages unsettled
    assert compiled._CompileClock.count - n0 == 2 and len(marks) == 4 and not owner.settled
    for n in (33, 7):                            # that graph is dynamic in N too: no further compile
        call(n, torch.float64)
    assert compiled._CompileClock.count - n0 == 2
    owner.graphs = 0
    owner.end_frame()                            # a frame that compiled nothing settles the stages
    assert owner.settled
