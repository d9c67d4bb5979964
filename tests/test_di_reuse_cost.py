"""The cheap ReSTIR DI reuse computes what shifting every sample would.

* :class:`DIShading` shades the one V-buffer: its ``hits`` are :func:`primary_hits` of the same rays;
* :meth:`DIShading.shading_rows` (one gather of a packed copy) holds exactly the rows of
  ``surf[idx]`` for the fields :func:`evaluate` and :func:`visibility` read;
* spatial reuse over empty reservoirs (W = 0 everywhere, e.g. a scene whose lights are all hidden)
  evaluates and traces nothing, yet still counts every accepted neighbour: M = M_i + Σ_j M_j and
  W = 0 (M never depends on sampled values).
"""
from __future__ import annotations

import dataclasses

import torch

import torch_restcv as trc
from torch_restcv.integrators import restir_di as di_mod
from torch_restcv.integrators.di.shading import SHADING_FIELDS, DIShading
from torch_restcv.integrators.restir_di import _y_empty
from torch_restcv.integrators.vbuffer import primary_hits
from torch_restcv.integrators.screen import similar, spatial_neighbors
from torch_restcv.numerics import GuardStats
from torch_restcv.reservoir import Reservoir
from torch_restcv.sampling import Dim, Sampler
from torch_restcv.scene.camera import generate_rays

RES = 12


def _renderer_and_surface(rays: bool = False):
    sc = trc.scenes.cornell_box("glossy", width=RES, height=RES)
    r = trc.Renderer(sc, trc.RenderConfig(method="restcv_di", width=RES, height=RES, aovs=[], threads=1))
    pix = torch.arange(RES * RES)
    o, d = generate_rays(sc.camera, torch.stack([(pix % RES).float() + 0.5, (pix // RES).float() + 0.5], -1), RES, RES)
    hit = r.ctx.intersector.intersect(o, d)
    hit.valid = hit.valid & (pix % 5 != 0)   # some lanes without a surface
    surf = DIShading.from_hits(r.ctx, hit, o, d)
    return (r, surf, hit, o, d) if rays else (r, surf)


def test_di_shades_the_one_vbuffer():
    """DI's V-buffer is ReSTIR PT's (:func:`primary_hits`, bit for bit); the reuse passes read its fields
    through the shading, with DI's rejection depth the ray distance t (PT's: |p - o|)."""
    r, surf, hit, o, d = _renderer_and_surface(rays=True)
    vb = primary_hits(r.ctx, hit, o, d)
    for f in dataclasses.fields(vb):
        assert torch.equal(getattr(surf.hits, f.name), getattr(vb, f.name)), f.name
    for name in ("valid", "p", "ng", "ns", "prim", "bary"):
        assert getattr(surf, name) is getattr(surf.hits, name), name
    on = hit.valid
    assert not bool(on.all()) and torch.equal(surf.depth[on], hit.t[on]) and bool((surf.depth[~on] == 0).all())
    assert torch.allclose(vb.depth, vb.t, rtol=1e-5, atol=1e-6)   # the same distance, computed two ways
    assert torch.equal(surf.ns[~on], torch.tensor([0.0, 0.0, 1.0]).expand(int((~on).sum()), 3))


def test_shading_rows_equal_full_rows():
    _, surf = _renderer_and_surface()
    idx = torch.randperm(len(surf), generator=torch.Generator().manual_seed(1))[:50]
    part, full = surf.shading_rows(idx), surf[idx]
    for name in SHADING_FIELDS:
        if name == "bsdf":
            for f in full.bsdf._lane_fields():
                assert torch.equal(getattr(part.bsdf, f), getattr(full.bsdf, f)), f
            continue
        a, b = getattr(part, name), getattr(full, name)
        assert a.dtype == b.dtype and torch.equal(a, b), name
    assert part.emission is None and part.rho is None   # only what evaluate / visibility read


def test_spatial_over_empty_reservoirs_costs_nothing_and_counts_every_neighbor(monkeypatch):
    r, surf = _renderer_and_surface()
    integ = r.integrator
    n = len(surf)
    M = torch.linspace(1.0, 3.0, n)
    res = Reservoir.empty(_y_empty(n, "cpu"))
    res.M = M.clone()
    res.F = torch.rand(n, 3, generator=torch.Generator().manual_seed(2))
    calls = []
    evaluate, visibility = di_mod.evaluate, di_mod.visibility

    def counted(name, fn):
        return lambda *a, **k: (calls.append(name), fn(*a, **k))[1]
    monkeypatch.setattr(di_mod, "evaluate", counted("evaluate", evaluate))
    monkeypatch.setattr(di_mod, "visibility", counted("visibility", visibility))
    monkeypatch.setattr(r.ctx.stages, "di_evaluate", counted("evaluate", r.ctx.stages.di_evaluate))   # (eager stages)
    sampler = Sampler(0, 0)
    key0 = sampler.key(torch.arange(n), 0)
    out, _ = integ._spatial(surf, res, sampler, key0, RES, RES, GuardStats())
    assert calls == ["evaluate"]                  # restcv_di: only the pixels' own g, once
    assert torch.equal(out.W, torch.zeros(n))
    # Expected confidence: every neighbour that passes the geometric test, empty or not.
    opt = integ.opt
    u_start = Sampler.uniform(key0, 0, Dim.EXTRA0, 1)[:, 0]
    nbr, on = spatial_neighbors(RES, RES, u_start, int(opt.neighbors), opt.radius, integ.table)
    ok = on & surf.valid & surf.valid[nbr] & similar(surf.ns, surf.depth, surf.ns[nbr], surf.depth[nbr],
                                                     opt.normal_threshold, opt.depth_threshold)
    expected = M + (ok * M[nbr]).sum(0)
    assert ok.any()
    assert torch.allclose(out.M, expected, rtol=1e-6, atol=0)
