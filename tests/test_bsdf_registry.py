"""The BSDF registry (torch_restcv/materials/registry.py): every per-kind table is derived from the kinds'
declarations, every BSDF type the loader knows is declared, and a BSDF declared in one place (here, a
toy registered by the test) loads from XML and renders with every kind of method, no other file edited."""
import math

import pytest
import torch

import torch_restcv as trc
from torch_restcv.errors import SceneError
from torch_restcv.integrators.di.shading import PROXY_TERMS, proxy_weights
from torch_restcv.materials import BSDFSample, BSDFSpec, LobeFlags, MaterialKind, MaterialTable, registry
from torch_restcv.materials import parse as P
from torch_restcv.materials._warp import square_to_cosine_hemisphere
from torch_restcv.scene import features, loader

SPECS = registry.specs()


def _directions(n=256, seed=3):
    g = torch.Generator().manual_seed(seed)
    v = torch.randn(n, 3, generator=g)
    return v / v.norm(dim=-1, keepdim=True), torch.rand(n, generator=g), torch.rand(n, 2, generator=g)


def _minimal(spec: BSDFSpec) -> dict:
    """A valid dict of the kind (its defaults; the rough kinds whose IORs must differ have defaults that do)."""
    return {"type": spec.types[0]}


def test_material_kind_is_the_declarations():
    """MaterialKind: NONE, then one member per built-in spec, named and numbered by the registry."""
    assert MaterialKind.NONE == 0
    builtin = [s for s in SPECS if s.name in MaterialKind.__members__]
    assert [(m.name, int(m)) for m in MaterialKind if m.name != "NONE"] == [(s.name, s.code) for s in builtin]
    assert [s.code for s in SPECS] == list(range(1, len(SPECS) + 1))
    # the codes the project has always had (stored nowhere, but frames must not change with a refactor)
    assert (MaterialKind.DIFFUSE, MaterialKind.CONDUCTOR, MaterialKind.PRINCIPLED) == (1, 3, 11)


def test_derived_tables_agree_with_the_declarations():
    tab = registry.tables()
    assert tab.by_code == {s.code: s for s in SPECS}
    assert tab.by_type == {t: s for s in SPECS for t in s.types}
    assert set(tab.delta_only) == {s.code for s in SPECS if s.lobes and not s.lobes & ~LobeFlags.DELTA}
    assert tab.has_delta == {s.code for s in SPECS if s.lobes & LobeFlags.DELTA}
    glossy = LobeFlags.GLOSSY_REFLECTION | LobeFlags.GLOSSY_TRANSMISSION
    assert tab.glossy == {s.code for s in SPECS if s.lobes & glossy}
    assert set(tab.transmissive) == {s.code for s in SPECS if s.lobes & LobeFlags.TRANSMISSION and not s.transmission}
    assert set(tab.albedo_below) == {s.code for s in SPECS if s.albedo_below}
    # the Mitsuba type sets of the loader and of SceneFeatures are the registry's
    types = {t for s in SPECS for t in s.types}
    assert loader.BSDF_TYPES is registry.MITSUBA_TYPES
    assert loader.BSDF_TYPES == types | set(registry.WRAPPERS) | set(registry.PERTURBATIONS) \
        | set(registry.MITSUBA_UNSUPPORTED)
    assert features.GLOSSY_TYPES == {t for s in SPECS if s.lobes & glossy for t in s.types}
    assert features.DELTA_TYPES == {t for s in SPECS if s.lobes & LobeFlags.DELTA for t in s.types} | {"mask"}
    assert set(registry.supported_types()) == types | set(registry.WRAPPERS) | set(registry.PERTURBATIONS)
    for s in SPECS:
        assert all(p is None or p in PROXY_TERMS for p in s.proxy), s.name
        assert s.textures <= s.params, s.name


@pytest.mark.parametrize("spec", SPECS, ids=lambda s: s.name)
def test_each_kind_behaves_as_declared(spec):
    """One material of the kind: its table flags, lanes and kernels match its spec."""
    table = MaterialTable([_minimal(spec)])
    assert table.kinds == {spec.code}
    assert table.has_delta == bool(spec.lobes & LobeFlags.DELTA)
    assert table.has_glossy == bool(spec.lobes & (LobeFlags.GLOSSY_REFLECTION | LobeFlags.GLOSSY_TRANSMISSION))
    wo, u1, u2 = _directions()
    bsdf = table.gather(torch.zeros(len(wo), dtype=torch.int64))
    assert bool((bsdf.is_delta() == spec.delta_only).all())
    if spec.transmission is None:
        assert bool((bsdf.has_transmission == bool(spec.lobes & LobeFlags.TRANSMISSION)).all())
    bs = bsdf.sample(wo, u1, u2)
    sampled = {int(x) for x in bs.lobe[bs.valid].unique().tolist()}
    assert all(LobeFlags(x) & spec.lobes == LobeFlags(x) for x in sampled), (spec.name, sampled)
    r = bsdf.roughness()
    if not callable(spec.roughness) and spec.roughness != "alpha":
        assert bool((r == float(spec.roughness)).all())
    dw, sw, _ = proxy_weights(bsdf, wo, bsdf.albedo(wo))
    if spec.proxy[0] is None:
        assert bool((dw == 0).all()), spec.name
    if spec.proxy[1] is None:
        assert bool((sw == 0).all()), spec.name
    # an undeclared parameter is an error naming the type
    with pytest.raises(SceneError, match=f"unknown parameter of a '{spec.types[0]}' BSDF"):
        MaterialTable([dict(_minimal(spec), not_a_parameter=1.0)])


def test_every_loader_bsdf_type_is_declared(tmp_path):
    """Each Mitsuba BSDF type the loader knows is a declared kind, a wrapper, or a known-unsupported plugin
    (which loads as a SceneError naming it as not supported)."""
    for t in sorted(loader.BSDF_TYPES):
        assert (registry.spec_of_type(t) is not None or t in registry.WRAPPERS or t in registry.PERTURBATIONS
                or t in registry.MITSUBA_UNSUPPORTED), t
    for t in registry.MITSUBA_UNSUPPORTED:
        assert t not in registry.supported_types()
    xml = tmp_path / "s.xml"
    xml.write_text(_scene_xml('<bsdf type="hair"/>'))
    with pytest.raises(SceneError, match="'hair' is not supported"):
        trc.load_scene(xml)


# ---- A toy BSDF declared in this file only -------------------------------------------------------
def _toy_eval_pdf(b, wo, wi):
    active = (wo[:, 2] > 0) & (wi[:, 2] > 0)
    pdf = torch.where(active, wi[:, 2] / math.pi, torch.zeros_like(wi[:, 2]))
    return b.diffuse * pdf[:, None], pdf


def _toy_sample(b, wo, u1, u2):
    wi = square_to_cosine_hemisphere(u2)   # the package's warp: the same directions as diffuse's
    pdf = wi[:, 2] / math.pi
    valid = (wo[:, 2] > 0) & (pdf > 0)
    return BSDFSample(wi=wi, weight=torch.where(valid[:, None], b.diffuse, torch.zeros_like(b.diffuse)),
                      pdf=torch.where(valid, pdf, torch.zeros_like(pdf)), delta=torch.zeros_like(valid),
                      lobe=torch.where(valid, int(LobeFlags.DIFFUSE_REFLECTION), 0).to(torch.int64),
                      eta=torch.ones_like(pdf), valid=valid)


def _toy_parse(ctx, d, slot):
    slot.diffuse = P.spectrum(ctx, d, "albedo", 0.5)   # stored where the kernels read it


TOY = BSDFSpec("TOY_LAMBERT", ("toylambert",), LobeFlags.DIFFUSE_REFLECTION, params=frozenset({"albedo"}),
               textures=frozenset({"albedo"}), parse=_toy_parse, eval_pdf=_toy_eval_pdf, sample=_toy_sample,
               albedo=lambda b, wo: b.diffuse, roughness=1.0, proxy=("albedo", None))


@pytest.fixture
def toy():
    spec = registry.register(TOY)
    try:
        yield spec
    finally:
        registry.unregister(spec)


def _scene_xml(floor_bsdf: str) -> str:
    return f"""<scene version="3.0.0">
  <integrator type="path"><integer name="max_depth" value="3"/></integrator>
  <sensor type="perspective">
    <float name="fov" value="60"/>
    <transform name="to_world"><lookat origin="0, 1.5, 2.5" target="0, 0, 0" up="0, 1, 0"/></transform>
    <film type="hdrfilm"><integer name="width" value="10"/><integer name="height" value="10"/>
      <rfilter type="box"/></film>
  </sensor>
  <shape type="rectangle">
    <transform name="to_world"><rotate x="1" angle="-90"/><scale value="2"/></transform>
    {floor_bsdf}
  </shape>
  <shape type="rectangle">
    <transform name="to_world"><rotate x="1" angle="90"/><scale value="0.5"/><translate y="1.5"/></transform>
    <emitter type="area"><rgb name="radiance" value="8, 7, 6"/></emitter>
  </shape>
</scene>"""


def test_a_registered_toy_bsdf_loads_from_xml_and_renders(tmp_path, toy):
    """The toy (a constant-albedo Lambertian under a new type name, declared above) needs no other file:
    the loader accepts it, the table dispatches to its kernels, and every method renders it; its frames
    agree with ``diffuse`` of the same reflectance (the same model)."""
    assert "toylambert" in loader.BSDF_TYPES and registry.spec_of_type("toylambert") is toy
    assert toy.code == len(SPECS) + 1 and toy.name not in MaterialKind.__members__
    (tmp_path / "toy.xml").write_text(_scene_xml('<bsdf type="toylambert"><rgb name="albedo" value="0.2, 0.5, 0.8"/>'
                                                 '</bsdf>'))
    (tmp_path / "ref.xml").write_text(_scene_xml('<bsdf type="diffuse"><rgb name="reflectance" value="0.2, 0.5, 0.8"/>'
                                                 '</bsdf>'))
    scene, ref = trc.load_scene(tmp_path / "toy.xml"), trc.load_scene(tmp_path / "ref.xml")
    assert scene.materials[0]["type"] == "toylambert"
    table = MaterialTable(scene.materials)
    # the toy and the light's default diffuse
    assert table.kinds == {toy.code, int(MaterialKind.DIFFUSE)} and not table.has_delta and not table.has_glossy
    for method in ("pt", "restir_di", "restcv_di", "restir_pt", "restcv"):
        cfg = trc.RenderConfig(method=method, seed=5, aovs=[], threads=1)
        a = trc.Renderer(scene, cfg).render_frame().color
        b = trc.Renderer(ref, cfg).render_frame().color
        assert torch.isfinite(a).all() and float(a.mean()) > 0, method
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5, msg=method)
    with pytest.raises(SceneError, match="unknown parameter of a 'toylambert' BSDF"):
        MaterialTable([{"type": "toylambert", "reflectance": 0.5}])


def test_unregistered_toy_is_gone(tmp_path):
    """After the fixture's unregister, the type is unknown again and the tables are the built-ins'."""
    spec = registry.register(TOY)
    registry.unregister(spec)
    assert "toylambert" not in loader.BSDF_TYPES and registry.spec_of_type("toylambert") is None
    assert registry.specs() == SPECS
    (tmp_path / "toy.xml").write_text(_scene_xml('<bsdf type="toylambert"/>'))
    with pytest.raises(SceneError):
        trc.load_scene(tmp_path / "toy.xml")
    with pytest.raises(ValueError, match="built-in"):
        registry.unregister(SPECS[0])


def test_blend_roughness_does_not_depend_on_earlier_calls():
    """A blend whose first BSDF is diffuse: its roughness is the rough partner's alpha whether or not an
    albedo / eval call came first (the all-diffuse shortcut once looked only at the first BSDF's kinds,
    which those calls record, so ReSTIR DI's proxy lobe, computed after the albedo, saw alpha = 1)."""
    blend = {"type": "blendbsdf", "weight": 0.5,
             "bsdf_0": {"type": "diffuse", "reflectance": 0.5},
             "bsdf_1": {"type": "roughconductor", "alpha": 0.1, "material": "Au"}}
    wo, _, _ = _directions()
    idx = torch.zeros(len(wo), dtype=torch.int64)
    fresh = MaterialTable([blend]).gather(idx).roughness()
    after = MaterialTable([blend]).gather(idx)
    after.albedo(wo)
    assert torch.allclose(fresh, torch.full_like(fresh, 0.1), atol=1e-6), fresh[:4]
    assert torch.equal(after.roughness(), fresh)
