#!/usr/bin/env python3
"""Study (not a test): how inductor's CPU code handles the arithmetic of our compiled stages, by data layout.

The stages' graphs gather triangle and material rows and then do 3-vector arithmetic on (N, 3) tensors mixed
with (N,) lane values. Reading the generated C++ (``torch._inductor.config.cpp.enable_kernel_profile``, the
kernels in ``TORCHINDUCTOR_CACHE_DIR``) shows those loops scalar over the lanes (docs/performance.md,
"Measured and left out", ninth session). This script times one stand-in of the reconnection's geometry: three
vertices gathered per lane, the triangle's normal, the direction to a point on it, the squared distance,
both cosines and a local frame. It runs, in one process and on the same data:

- ``aos eager``: (N, 3) tensors, eager ops;
- ``aos compiled``: the same function compiled, its gathers inside the graph (the form of our stages);
- ``aos gathered first``: the three vertex gathers eager (``index_select``), then the compiled arithmetic;
- ``soa compiled``: x, y, z as separate (N,) tensors, gathers inside the graph;
- ``soa gathered first``: the gathers eager (``index_select`` per component), then the compiled arithmetic on
  contiguous (N,) lanes;
- ``aos lane split``: the AoS function compiled with the stages' options (``lane_split.inductor_options()``: the
  graph pass that splits the (N, 3) tensors into lane tensors);
- ``aos lane split, tiling off``: the same with inductor's tiling heuristic off (it vectorises the loops with
  strided loads and gathers too).

    python scripts/inductor_layouts.py                   # 86k lanes (a 128x128 spatial shift batch)
    python scripts/inductor_layouts.py --lanes 300000 --no-index-checks

``--no-index-checks`` compiles with ``assert_indirect_indexing`` off (inductor's per-gather bounds test).
One torch thread; prints the median of ``--repeats`` calls of each form, and the largest difference of the
compiled forms' result from eager's.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from torch_restcv.integrators.lane_split import inductor_options  # noqa: E402


def geometry_aos(p, n, tri, verts):
    """(N,) cosine-weighted inverse squared distance and the (N, 3) unit face normal: the AoS form."""
    return _arith_aos(p, n, verts[tri[:, 0]], verts[tri[:, 1]], verts[tri[:, 2]])


def _arith_aos(p, n, v0, v1, v2):
    """:func:`geometry_aos` after its gathers (every argument (N, 3))."""
    e1, e2 = v1 - v0, v2 - v0
    ng = torch.linalg.cross(e1, e2)
    ng = ng / ng.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    d = v0 + 0.3 * e1 + 0.2 * e2 - p
    d2 = (d * d).sum(-1)
    w = d / d2.sqrt().unsqueeze(-1)
    cos_k, cos_r = (w * n).sum(-1), -(w * ng).sum(-1)
    # Local x axis of the frame around n (Duff et al. 2017) and w's coordinate on it.
    s = torch.copysign(torch.ones_like(n[:, 2]), n[:, 2])
    a = -1.0 / (s + n[:, 2])
    x_axis = torch.stack([1 + s * n[:, 0] * n[:, 0] * a, s * n[:, 0] * n[:, 1] * a, -s * n[:, 0]], -1)
    g = torch.where((cos_k > 0) & (cos_r > 0), cos_k * cos_r / d2, torch.zeros_like(d2))
    return g * (1 + (w * x_axis).sum(-1)), ng


def _arith_soa(px, py, pz, nx, ny, nz, v0x, v0y, v0z, v1x, v1y, v1z, v2x, v2y, v2z):
    """:func:`geometry_aos` on separate components (every argument (N,))."""
    e1x, e1y, e1z = v1x - v0x, v1y - v0y, v1z - v0z
    e2x, e2y, e2z = v2x - v0x, v2y - v0y, v2z - v0z
    gx, gy, gz = e1y * e2z - e1z * e2y, e1z * e2x - e1x * e2z, e1x * e2y - e1y * e2x
    inv = 1.0 / (gx * gx + gy * gy + gz * gz).sqrt().clamp_min(1e-12)
    gx, gy, gz = gx * inv, gy * inv, gz * inv
    dx, dy, dz = (v0x + 0.3 * e1x + 0.2 * e2x - px, v0y + 0.3 * e1y + 0.2 * e2y - py,
                  v0z + 0.3 * e1z + 0.2 * e2z - pz)
    d2 = dx * dx + dy * dy + dz * dz
    r = 1.0 / d2.sqrt()
    wx, wy, wz = dx * r, dy * r, dz * r
    cos_k, cos_r = wx * nx + wy * ny + wz * nz, -(wx * gx + wy * gy + wz * gz)
    s = torch.copysign(torch.ones_like(nz), nz)
    a = -1.0 / (s + nz)
    lx = wx * (1 + s * nx * nx * a) + wy * (s * nx * ny * a) + wz * (-s * nx)
    g = torch.where((cos_k > 0) & (cos_r > 0), cos_k * cos_r / d2, torch.zeros_like(d2))
    return g * (1 + lx), gx, gy, gz


def geometry_soa(px, py, pz, nx, ny, nz, tri, vx, vy, vz):
    """:func:`_arith_soa` with its gathers (``tri`` (N, 3) int64, the vertex components (V,))."""
    corners = [c[tri[:, k]] for k in range(3) for c in (vx, vy, vz)]
    return _arith_soa(px, py, pz, nx, ny, nz, *corners)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lanes", type=int, default=86_000)
    ap.add_argument("--triangles", type=int, default=20_000)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--no-index-checks", action="store_true", help="compile with assert_indirect_indexing off")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    n_l = a.lanes
    p = torch.rand(n_l, 3, generator=g)
    n = torch.nn.functional.normalize(torch.randn(n_l, 3, generator=g), dim=-1)
    verts = torch.rand(3 * a.triangles, 3, generator=g)
    tri = torch.randint(0, 3 * a.triangles, (n_l, 3), generator=g)
    p_c, n_c, v_c = p.T.contiguous(), n.T.contiguous(), verts.T.contiguous()
    tri_c = tri.T.contiguous()
    opts = {"assert_indirect_indexing": False} if a.no_index_checks else None
    aos_c = torch.compile(geometry_aos, dynamic=False, options=opts)
    soa_c = torch.compile(geometry_soa, dynamic=False, options=opts)
    arith_c = torch.compile(_arith_soa, dynamic=False, options=opts)
    arith_aos_c = torch.compile(_arith_aos, dynamic=False, options=opts)
    split_c = torch.compile(geometry_aos, dynamic=False, options={**(opts or {}), **inductor_options()})
    split_untiled_c = torch.compile(geometry_aos, dynamic=False, options={**(opts or {}), **inductor_options(),
                                                                          "cpp.enable_tiling_heuristics": False})
    tri_cols = [tri[:, k].contiguous() for k in range(3)]

    def aos_gathered_first():
        return arith_aos_c(p, n, *(verts.index_select(0, i) for i in tri_cols))

    def gathered_first():
        corners = [c.index_select(0, tri_c[k]) for k in range(3) for c in v_c]
        return arith_c(*p_c, *n_c, *corners)

    forms = {"aos eager": lambda: geometry_aos(p, n, tri, verts),
             "aos compiled": lambda: aos_c(p, n, tri, verts),
             "aos gathered first": aos_gathered_first,
             "soa compiled": lambda: soa_c(*p_c, *n_c, tri, *v_c),
             "soa gathered first": gathered_first,
             "aos lane split": lambda: split_c(p, n, tri, verts),
             "aos lane split, tiling off": lambda: split_untiled_c(p, n, tri, verts)}
    ref = forms["aos eager"]()[0]
    times = {k: [] for k in forms}
    for f in forms.values():   # compile and warm up
        for _ in range(3):
            f()
    for _ in range(a.repeats):   # the forms in turn, so that a load change hits them alike
        for k, f in forms.items():
            t0 = time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t0)
    base = statistics.median(times["aos compiled"])
    print(f"{n_l} lanes, {a.triangles} triangles, index checks {'off' if a.no_index_checks else 'on'}")
    for k, f in forms.items():
        t = statistics.median(times[k])
        diff = float((f()[0] - ref).abs().max())
        print(f"{k:27s} {1e3 * t:8.2f} ms   {base / t:5.2f}x of 'aos compiled'   max |diff| {diff:.2e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
