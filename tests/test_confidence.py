"""Confidence M depends on geometry, candidate counts and the neighbour pattern only, never on sampled values.

Why (``torch_restcv/cv.py``, "Why M must not depend on sampled values"): the Talbot and pairwise MIS
weights and the CV blend weights built on the M's are a partition of unity for every *fixed* set of
M's. An M that counts a neighbour only when it holds a sample (the former rule) correlates those
weights with the estimates they weight and biases the next frames; so every merge adds the whole M
of each neighbour that passed the V-buffer rejection, empty or not (M = M_i + sum_j M_j).

How it is checked, on the renderer's own code (``trc.Renderer``, every pass as a user runs it):

* ``test_confidence_independent_of_samples``: the diffuse Cornell box and two variants with the
  same geometry, camera path (it moves before frame 2) and seed, whose materials empty many
  reservoirs, must give bit-identical M at every pixel and frame, for the path reservoirs *and* the
  ReSTIR DI reservoirs (the method's own, or the one adding the path methods' direct light). The
  variants empty reservoirs under every target the methods use: ``black`` (black floor and tall box,
  the scene of tests/test_restcv.py::test_confidence_independent_of_samples, which this test
  supersedes) empties those of the luminance targets (``restir_di``, the path reservoirs); ``delta``
  (black floor, smooth-conductor boxes: delta-only BSDFs) empties the DI reservoirs under *any*
  target, including the albedo-normalised proxy target of ``restcv_di``, which does not see a black
  diffuse surface (with the ``black`` variant alone no ``restcv_di`` neighbour is emptied, and the
  empty-neighbour rule passed). The test asserts that the variants do change which reservoirs are
  empty (>= 10 pixels in every frame, for every reservoir kind), so it cannot become vacuous.
* ``test_di_spatial_confidence_counts_every_accepted_neighbour``: on the first frame (no history)
  DI's spatial pass must add exactly one M_j = 1 per accepted neighbour, so sum_i (M_i - 1) equals
  the accepted-neighbour count the renderer reports (``di.spatial_neighbors`` x hit pixels), on the
  ``delta`` scene, whose many empty reservoirs the test checks.

Checked by mutations in a copy of the repository, each counting only non-empty reservoirs: in DI's
spatial pass (``ReSTIRDI._spatial``) every case of both tests fails, ``restcv_di`` included; in DI's
temporal pass (``ReSTIRDI._temporal``) every method's case of the first test fails (frame 1); in
ReSTIR PT's spatial pass (``spatial_reuse``) the path methods' cases; in its temporal pass
(``temporal_reuse``) ``restir_pt``'s and ``restcv``'s (``stcv`` keeps its own sample and M there).
"""
import dataclasses

import pytest
import torch

import torch_restcv as trc
from torch_restcv.scene.builtin import cornell_box_dict

METHODS = ["restir_di", "restcv_di", "restir_pt", "restcv", "stcv"]
SIZE = 16
FRAMES = 4          # the camera moves before frame 2 (reprojected temporal reuse)
SEED = 5

_BLACK = {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0] * 3}}}
_MIRROR = {"type": "twosided", "bsdf": {"type": "conductor", "material": "none"}}


def _scenes():
    """The diffuse Cornell box and two variants with the same geometry: ``black`` (black floor and tall
    box: empties the luminance targets' reservoirs, the scene of the test this one replaces,
    tests/test_restcv.py::test_confidence_independent_of_samples) and ``delta`` (black floor,
    smooth-conductor boxes: also empties the DI reservoirs of the proxy target)."""
    black = cornell_box_dict("diffuse", width=SIZE, height=SIZE)
    black["floor"]["bsdf"] = black["tall_box"]["bsdf"] = _BLACK
    delta = cornell_box_dict("diffuse", width=SIZE, height=SIZE)
    delta["floor"]["bsdf"] = _BLACK
    delta["tall_box"]["bsdf"] = delta["short_box"]["bsdf"] = _MIRROR
    return {"base": trc.scenes.cornell_box("diffuse", width=SIZE, height=SIZE), "black": trc.load_scene(black),
            "delta": trc.load_scene(delta)}


def _renderer(scene, method):
    return trc.Renderer(scene, trc.RenderConfig(method=method, max_depth=4, seed=SEED, aovs=[],
                                                pt_reuse={"radius": 6.0}, di={"radius": 6.0}))


def _sequence(scene, method):
    """Per frame: {"pt": (M, W), "di": (M, W)} of the reservoirs the renderer keeps (those it has)."""
    r = _renderer(scene, method)
    cam = scene.camera
    moved = dataclasses.replace(cam, to_world=cam.to_world.clone())
    moved.to_world[0, 3] += 0.05
    out = []
    for f in range(FRAMES):
        if f == 2:
            r.set_camera(moved)
        r.render_frame()
        states = {"pt": r._pt_state, "di": r._di_state}
        out.append({k: (st.reservoir.M.clone(), st.reservoir.W.clone()) for k, st in states.items() if st is not None})
    return out


def _emptiness_differs(seq_a, seq_b, kind) -> int:
    """Fewest pixels, over the frames, whose reservoir is empty in one sequence and not in the other:
    a sample-dependent M can only differ between the scenes there and around."""
    return min(int(((a[kind][1] > 0) != (b[kind][1] > 0)).sum()) for a, b in zip(seq_a, seq_b))


@pytest.mark.parametrize("method", METHODS)
def test_confidence_independent_of_samples(method):
    """Same geometry, camera path and seed, different materials: identical M of every reservoir kept
    (path and DI) at every pixel and frame, moving camera included; reuse did merge (M > 2). For every
    reservoir kind, some variant's empty reservoirs differ from the base scene's at >= 10 pixels in
    every frame (with the proxy target only the ``delta`` variant's do: ``restcv_di``'s DI reservoirs
    do not see a black floor)."""
    seqs = {name: _sequence(scene, method) for name, scene in _scenes().items()}
    base = seqs.pop("base")
    assert set(base[0]) == ({"di"} if method.endswith("_di") else {"pt", "di"})
    for kind in base[0]:
        differs = {name: _emptiness_differs(base, seq, kind) for name, seq in seqs.items()}
        assert max(differs.values()) >= 10, f"{method} {kind}: the variants empty too few other reservoirs {differs}"
    for name, seq in seqs.items():
        for f, (a, b) in enumerate(zip(base, seq)):
            for kind in a:
                Ma, Mb = a[kind][0], b[kind][0]
                assert torch.equal(Ma, Mb), \
                    f"{method} {kind} frame {f} ({name}): M depends on sampled values at {int((Ma != Mb).sum())} pixels"
    for kind in base[-1]:
        assert float(base[-1][kind][0].max()) > 2.0, f"{method} {kind}: no reuse merged history and neighbours"


@pytest.mark.parametrize("method", ["restir_di", "restcv_di", "restcv"])
def test_di_spatial_confidence_counts_every_accepted_neighbour(method):
    """First frame, DI reservoirs: every initial M is 1, so after the spatial pass
    sum_i (M_i - 1) = number of accepted (pixel, neighbour) pairs = ``di.spatial_neighbors`` x hit
    pixels, the renderer's own count of neighbours that passed the V-buffer rejection; an M that
    skipped empty neighbours falls short of it. Scene: the one with delta-only boxes (their DI
    reservoirs are empty under every target), checked to have many empty reservoirs."""
    r = _renderer(_scenes()["delta"], method)
    frame = r.render_frame()
    res = r._di_state.reservoir
    hits = int(r._di_state.surface.valid.sum())
    assert int((res.W[r._di_state.surface.valid] == 0).sum()) >= 30   # many neighbours really are empty
    accepted = frame.stats["di.spatial_neighbors"] * hits
    assert accepted >= 100                                            # neighbours were accepted at all
    assert float((res.M - 1.0).sum()) == pytest.approx(accepted, rel=1e-6, abs=1e-3)
