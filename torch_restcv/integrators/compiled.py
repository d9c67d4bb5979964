"""Compiled bounce and shift stages: the one home of ``RenderConfig.compile``.

The bounce engine (:mod:`.bounce`) and the hybrid shift (:mod:`torch_restcv.shift.hybrid`) ask the
render context for their stage functions (``ctx.stages.shade(ctx, si, wo)``,
``ctx.stages.reconnect(...)``, ...); a :class:`Stages` hands out either the eager functions
of :mod:`.bounce` / the shift or ``torch.compile(fn, fullgraph=True)`` versions of them (inductor: C++ on CPU,
Triton on CUDA), which fuse each stage's elementwise ops into a few kernels. Dynamic are exactly
the lane count N (the leading axis of every per-lane tensor argument) and the vertex index
``depth``; every other size (3-vectors, table widths) is static, so that the generated loops run
over N: with ``dynamic=True`` the 3 of an (N, 3) tensor becomes a symbol, and the C++ loops
vectorise that axis of length 3 (16 float lanes each), which made ``sample_emitter`` 1.2x faster
instead of 1.5x. Inductor's stages run the lane split (:mod:`.lane_split`, :data:`LANE_SPLIT`): a pass over the
lowered graph that splits those (N, 3) tensors into three (N,) lane tensors, so that the loops run over the
lanes, vectorised, as they would in code written over separate x, y, z (``pt`` frames 1.3x faster). The
compiled functions are made once per process (``_COMPILED``) and shared by every renderer; inductor's
on-disk cache (``TORCHINDUCTOR_CACHE_DIR``, default ``/tmp/torchinductor_<user>``) is left on, so a later process compiles a stage in seconds instead of
tens of seconds.

Policy (``RenderConfig.compile``, measured in docs/performance.md):

================ ===============================================================================
``off``          eager stages (the default: on the CPU the compile costs 7-18 s with a warm cache,
                 50-65 s cold, and saves 5-70 ms a frame, so it pays back only after hundreds of
                 frames).
``on``           compiled stages from the first frame (it carries the compile time).
``auto``         eager for the first :data:`AUTO_AFTER_FRAMES` frames of a renderer, compiled from
                 then on: the ski-rental rule. A renderer switches once the eager overhead it has
                 already paid about equals the (warm-cache) compile cost, so the time a job loses
                 to the choice is at most about twice what the better choice in hindsight would
                 have lost, whatever its length; short renders, tests and references never compile.
================ ===============================================================================

Multi-material scenes: while a stage is traced, ``SurfaceBSDF`` dispatches its kinds *masked* (every
kind of the scene's material table on all lanes, picked with ``where``; the table's kind codes are a
Python constant of the graph, guarded, so a scene with another kind set gets its own graph, up to
the stages' :data:`RECOMPILE_LIMIT` per stage and process) and the microfacet kernels take their
data-independent branches, so the BSDF stages compile there too (docs/performance.md, "Masked BSDF
dispatch"). What still cannot be traced is left eager as below: the texture lookups (``nonzero`` per
texture), ``blendbsdf`` (its sub-batches in ``materials/composite.py``) and normal / bump maps.

A stage that dynamo cannot capture as one graph (``fullgraph``: a data-dependent branch such as a
``nonzero`` sub-batch), or whose compile fails for any other reason, raises while it is traced or
built, before any of it runs; that call is rerun eagerly (an
error of the stage itself is then raised by the eager code) and the stage stays eager for this
renderer, with a warning, listed in ``frame.stats["compile.eager"]``. Compiled stages agree with the
eager ones to float rounding (inductor reorders arithmetic), not bit for bit.

A stage may hold a ray query: :func:`.bounce.sample_emitter_visible` traces its shadow rays through the
``torch_restcv::occluded`` custom op (accel/ops.py), which dynamo keeps as one opaque node of the
graph; the intersector's id is passed as ``scene_id``, a dynamic int (``dynamic_sources``), so every
renderer shares the one graph. The hybrid shift's :data:`SHIFT_STAGES` do the same: ``reconnect``
(the reconnection with its visibility ray, ``occluded``) and ``replay_vertex`` (one replayed prefix
vertex with its continuation ray, ``intersect``); the shift's row selections (``nonzero`` of the
lanes still alive, the gathers and scatters of their rows) stay eager between the graphs. ReSTIR DI's
:data:`DI_STAGES` do the same for the direct light: the whole initial pass (light sampling and the K BSDF
evaluations per pixel, the BSDF candidate with its ray, the RIS pick and the chosen sample's shadow ray, over
every pixel with those that cannot resample masked), every evaluation of a light sample at a surface, and the
reuse passes' cross evaluations with the gathers of their rows and their shadow rays (the passes compact the rows that
hold a sample first: 1 % to 75 % of them, so masking the others would cost more). A DI stage's lane count is
that of its surfaces (``len`` of the DIShading batch; ``di_evaluate_rows``: its m pairs, and the P rows of the
V-buffer it gathers from are lanes too) and, with ``per_surface`` = k, the k N light samples'. ReSTIR PT's :data:`CANDIDATE_STAGES` are the candidate
recorder's work at a vertex (every event of the vertex as a path sample with its streaming choice, and the
rc-vertex tracking of the continuing path); the reservoir rows' gather and write-back stay eager between
them. ``pt``'s recorder runs its whole vertex as one graph, :data:`PT_STAGES` (``radiance_vertex``: the
interaction, emitter hit, shading, NEE with its shadow rays, BSDF sampling, roulette and the next ray), where
the scene lets a graph hold its shading and NEE (``MaterialTable.traceable``, no delta lights); the
bounce engine then calls no other stage. ReSTIR PT's candidate recorder does the same there,
:data:`CANDIDATE_VERTEX_STAGES` (``candidate_vertex``: that vertex with the candidate stages' work inside), and
the hybrid shift's ``reconnect`` runs on every lane of a shift batch with the reconnecting lanes as its mask
(no row gathers of its arguments). The reuse passes' own arithmetic has :data:`PASS_STAGES`: a spatial round's
pair terms (the pairwise MIS weights, the resampling weights and the CV modes' merge terms of every accepted pair)
and the temporal pass's terms (Talbot weights, pick, W, the CV update), over rows the domain gathers before the call,
so that the graph reads contiguous lanes only. A stage compiles in the first frame that calls it (the
temporal pass's shifts: the second frame), one graph per argument layout it meets (a packed row gather
or a contiguous batch; the DI stages meet a few in the first frames of reuse).

``frame.stats`` (modes ``on`` / ``auto``): ``time.compile`` seconds spent compiling in the frame
(part of the stage time and ``time.total``), ``compile.graphs`` dynamo compilations in the frame
(one graph each; failed attempts included),
``compile.on`` whether the compiled stages ran, ``compile.eager`` the stages left eager.
"""
from __future__ import annotations

import dataclasses
import time
import warnings
from typing import Callable

import torch

from .. import profile as _profile
from . import lane_split as _lane_split
from ..shift import hybrid as _hybrid
from ..tracing import bounce

__all__ = ["Stages", "COMPILE_MODES", "AUTO_AFTER_FRAMES", "STAGES", "SHIFT_STAGES", "DI_STAGES", "CANDIDATE_STAGES",
           "PT_STAGES", "CANDIDATE_VERTEX_STAGES", "PASS_STAGES"]

#: The values of ``RenderConfig.compile``.
COMPILE_MODES = ("off", "on", "auto")

#: ``auto`` compiles from this frame of a renderer on: about the warm-cache compile cost (7-18 s)
#: over the per-frame saving (5-70 ms, Cornell box 128-256 px, 2 cores), docs/performance.md.
AUTO_AFTER_FRAMES = 400

#: The fixed-shape stages of :mod:`.bounce` that run compiled (no Embree call, no compaction). CPU time
#: of one 128x128 Cornell frame's calls (8 bounces, 15k lanes down to 200; one thread, eager ->
#: compiled): interaction 8.6 -> 4.9 ms, sample_emitter 11.0 -> 7.0 ms, sample_bsdf 10.1 -> 5.3 ms.
#: ``shade`` (5.4 -> 10.7 ms: its output is the ~20 fields of the BSDF batch, which the graph writes
#: out one by one where eager returns views of one gather) and ``emitter_hit`` (3.7 -> 4.6 ms) stay
#: eager.
STAGES = ("interaction", "sample_emitter", "sample_bsdf")
_WITH_QUERY = ("sample_emitter_visible",)   # bounce-engine stages whose graph holds a ray query (accel/ops.py)
#: The hybrid shift's stages (shift/hybrid.py), each a graph with its ray query: ``reconnect`` the
#: reconnection x'_k -> x_r (``_reconnect``: the interactions at x'_k and x_r, the BSDF evaluations at
#: x'_k and x_r, the geometry term, the Jacobian, the integrand and the edge's visibility ray through the
#: ``occluded`` op), ``replay_vertex`` one replayed prefix vertex (``_replay_vertex``: interaction,
#: shading, BSDF sampling with the source's uniforms, the invertibility check and the continuation ray
#: through the ``intersect`` op), ``replay_end`` the end of a path replayed to its last vertex (``_replay_end``:
#: interaction, shading, the emitter hit, NEE to area and delta lights with their shadow rays through the
#: ``occluded`` op). The compactions between them (``nonzero`` of the lanes that go on, their gathers and
#: scatters) stay eager in ``shift_paths``.
SHIFT_STAGES = ("reconnect", "replay_vertex", "replay_end")
#: ReSTIR DI's stages (integrators/restir_di.py, di/shading.py), each one graph: ``di_initial`` the initial pass
#: (``restir_di.initial_reservoirs``: the light candidates, i.e. light sampling, the K BSDF evaluations per pixel at
#: K N lanes and the RIS weights; the BSDF candidate with its ray through the ``intersect`` op; the RIS pick and the
#: chosen sample's shadow ray through ``occluded``; fixed shape, the pixels without a non-delta lobe masked; eager,
#: ``ReSTIRDI._initial`` compacts them), ``di_evaluate`` a light sample's
#: evaluation at a surface (``evaluate``: the CV's own terms, the shading) and ``di_evaluate_rows`` the reuse
#: passes' cross evaluations (``evaluate_rows``: the gathers of the V-buffer rows and light samples, the
#: evaluation and its shadow rays through the ``occluded`` op, at the rows that hold a sample, which the passes
#: compact). The passes' pair selections stay eager between them.
DI_STAGES = ("di_initial", "di_evaluate", "di_evaluate_rows")
#: ReSTIR PT's candidate stages (integrators/restir_pt/candidates.py), the candidate recorder's work at a vertex:
#: ``candidate_events`` every event of the vertex (its emitter hit, NEE and delta-light NEE as path samples, their
#: guards, RIS weights and the streaming choice against the lanes' reservoir rows: ``vertex_events``) and
#: ``candidate_scatter`` the rc-vertex tracking of the continuing path (``vertex_scatter``). The reservoir rows'
#: gather and write-back (three packed blocks) stay eager between them.
CANDIDATE_STAGES = ("candidate_events", "candidate_scatter")
#: ``pt``'s whole vertex as one graph (integrators/path.py ``radiance_vertex``: interaction, emitter hit, shading,
#: NEE with its shadow rays, the recorder's sum, BSDF sampling, roulette and the continuation ray, both ray
#: queries inside); the bounce engine calls it in place of the stages above for the ``pt`` recorder, and only the
#: compaction between vertices and the radiance scatter stay eager.
PT_STAGES = ("radiance_vertex",)
#: ReSTIR PT's candidate vertex as one graph (integrators/restir_pt/candidates.py ``candidate_vertex``: what
#: :data:`PT_STAGES` holds, with the candidate recorder's :data:`CANDIDATE_STAGES` and the rc rule's BSDF values in
#: place of the radiance sum); the bounce engine calls it in place of the stages above for the candidate recorder.
#: The reservoir rows' gather and write-back, the misses and the compaction between vertices stay eager.
CANDIDATE_VERTEX_STAGES = ("candidate_vertex",)
#: The reuse passes' own arithmetic, one graph each (integrators/passes.py), over rows the domains gather before
#: the call: ``path_pair_terms`` and ``light_pair_terms`` a spatial round's pair terms of ReSTIR PT and ReSTIR DI
#: (``restir_pt.reuse.path_pair_terms``, ``restir_di.light_pair_terms``: the pairwise MIS weights, the resampling
#: weights and, in the CV modes, the pairs' control-variate terms as the merge adds them) over the accepted pairs of
#: every slot; ``path_temporal_terms`` and ``light_temporal_terms`` the temporal pass at its accepted pixels (the
#: Talbot weights, the resampling weights, the pick and its W, the CV update of F); ``light_spatial_pick`` ReSTIR DI's
#: streaming of a round's candidates over every pixel and its W. The pair selection, the neighbour tests, ReSTIR PT's
#: pick (both slower as graphs: their row gathers), the merge's sums and the scatters of the results stay eager.
PASS_STAGES = ("path_pair_terms", "light_pair_terms", "path_temporal_terms", "light_temporal_terms", "light_spatial_pick")
_QUERY = _WITH_QUERY + SHIFT_STAGES + ("di_initial", "di_evaluate_rows") + PT_STAGES + CANDIDATE_VERTEX_STAGES   # stages that get the intersector's id as ``scene_id``



#: Stage functions that are not :mod:`.bounce`'s own (name -> function); ReSTIR DI's are added on first
#: use (:func:`_own`: restir_di imports the render context, which imports this module).
_OWN = {"reconnect": _hybrid._reconnect, "replay_vertex": _hybrid._replay_vertex, "replay_end": _hybrid._replay_end}


def _own() -> dict:
    """:data:`_OWN` with ReSTIR DI's :data:`DI_STAGES`, ReSTIR PT's :data:`CANDIDATE_STAGES` and
    :data:`CANDIDATE_VERTEX_STAGES`, and ``pt``'s :data:`PT_STAGES`."""
    if "di_evaluate" not in _OWN:
        from . import path, restir_di
        from .di import shading
        from .restir_pt import candidates, reuse

        _OWN.update(di_initial=restir_di.initial_reservoirs, di_evaluate=shading.evaluate,
                    di_evaluate_rows=shading.evaluate_rows,
                    candidate_events=candidates.vertex_events,
                    candidate_scatter=candidates.vertex_scatter, radiance_vertex=path.radiance_vertex,
                    candidate_vertex=candidates.candidate_vertex, path_pair_terms=reuse.path_pair_terms,
                    light_pair_terms=restir_di.light_pair_terms, path_temporal_terms=reuse.path_temporal_terms,
                    light_temporal_terms=restir_di.light_temporal_terms,
                    light_spatial_pick=restir_di.light_spatial_pick)
    return _OWN

_COMPILED: dict[tuple, Callable] = {}   # (stage name, backend, lane split) -> torch.compile wrapper, shared
_KERNELS: dict[str, int] = {}           # stage name -> kernels inductor generated for its latest graph


class _CompileClock:
    """Seconds and count of dynamo compilations in this process (dynamo's start / end callbacks,
    which bracket tracing, inductor's code generation and the C++ / Triton builds)."""

    seconds = 0.0
    count = 0
    _t0: float | None = None

    @classmethod
    def install(cls) -> None:
        # (Re)registered when absent: ``torch._dynamo.reset()`` clears dynamo's callbacks.
        from torch._dynamo.callback import callback_handler

        if cls._start not in callback_handler.start_callbacks:
            callback_handler.register_start_callback(cls._start)
        if cls._end not in callback_handler.end_callbacks:
            callback_handler.register_end_callback(cls._end)

    @classmethod
    def _start(cls, *args) -> None:
        cls._t0 = time.perf_counter()

    @classmethod
    def _end(cls, *args) -> None:
        if cls._t0 is not None:
            cls.seconds += time.perf_counter() - cls._t0
            cls.count += 1
            cls._t0 = None


#: Graphs a stage may compile per process (dynamo's ``recompile_limit``, 8 by default, raised for the stages'
#: calls only): one per scene kind set, argument layout and switch (ReSTIR DI's ``di_evaluate`` meets up to
#: about 8 in one method on one scene: the V-buffer's packed BSDF rows and the gathered ones, with and without
#: the CV integrand), so a process that renders several methods and scenes would otherwise run out.
RECOMPILE_LIMIT = 64

#: torch.compile backend of the stages: "inductor" (generated C++ / Triton kernels), or a backend's name or
#: callable. The tests of large multi-kind graphs and of the CV methods' stages set
#: :func:`.lane_split.split_eager`, which traces the same graphs, lane-splits them and runs them op by op,
#: without inductor's minutes of C++ code generation on a cold cache.
BACKEND = "inductor"


#: Whether inductor's stages run the lane split (:mod:`.lane_split`: the 3-vector arithmetic split into lane
#: tensors, 1.2-1.3x on ``pt`` frames, docs/performance.md "The lane split"). A switch for A/B measurements: a
#: renderer made after it changes gets the other compiled stages (both stay cached in the process).
LANE_SPLIT = True


def _compiled(name: str) -> Callable:
    """The process-wide compiled version of stage ``name`` (made on first use)."""
    key = (name, BACKEND, LANE_SPLIT)
    fn = _COMPILED.get(key)
    if fn is None:
        options = _lane_split.inductor_options() if BACKEND == "inductor" and LANE_SPLIT else None
        # dynamic=None: static sizes except those marked (_mark_lanes, dynamic_sources in __call__).
        fn = _COMPILED[key] = torch.compile(_own().get(name) or getattr(bounce, name), dynamic=None, fullgraph=True,
                                            backend=BACKEND, options=options)
    return fn


def _mark_lanes(obj, n, depth: int = 0) -> None:
    """Mark the lane axis (leading size ``n``, an int or a set of them; None: any leading size from 2) of every
    tensor in ``obj`` (a tensor, or a dataclass, tuple or dict of them, nested: Vertex -> SurfaceInteraction,
    SurfaceBSDF; the footprint rule's cone tuples; DI's light payloads) dynamic; all other sizes stay static."""
    if isinstance(obj, torch.Tensor):
        if obj.dim() >= 1 and (obj.shape[0] == n if isinstance(n, int) else obj.shape[0] >= 2 if n is None
                               else obj.shape[0] in n):
            torch._dynamo.maybe_mark_dynamic(obj, 0)
    elif depth < 3 and isinstance(obj, (tuple, list)):
        for x in obj:
            _mark_lanes(x, n, depth + 1)
    elif depth < 3 and isinstance(obj, dict):   # a DI light-sample payload
        for x in obj.values():
            _mark_lanes(x, n, depth + 1)
    elif depth < 3 and dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        names = _FIELDS.get(type(obj))
        if names is None:
            # The render context (the scene's tables, no lanes) holds no per-lane tensor, nor do the fields of
            # _NOT_LANES. Marking such a tensor would be permanent (the mark is an attribute of the tensor
            # object): a shared table whose size once equals a batch's lane count would be marked, and every
            # stage compiled before would recompile at its next call.
            names = _FIELDS[type(obj)] = () if hasattr(obj, "intersector") else tuple(
                f.name for f in dataclasses.fields(obj) if f.name not in _NOT_LANES)
        for name in names:
            _mark_lanes(getattr(obj, name), n, depth + 1)


_FIELDS: dict[type, tuple] = {}   # dataclass type -> the field names _mark_lanes walks
#: Dataclass fields that are shared tables, not lanes (``SurfaceBSDF.tables``: the BSDFs' lookup tables).
_NOT_LANES = frozenset({"tables"})


def _fresh(t):
    """``t`` itself when it is a contiguous tensor of its own, else a contiguous copy."""
    return t if t._base is None and t.is_contiguous() else t.clone(memory_format=torch.contiguous_format)


def _fresh_all(a):
    """:func:`_fresh` of a tensor argument, or of the tensors of a tuple argument (the footprint cone)."""
    if isinstance(a, torch.Tensor):
        return _fresh(a)
    if isinstance(a, tuple):
        return tuple(_fresh(x) if isinstance(x, torch.Tensor) else x for x in a)
    if isinstance(a, dict):
        return {k: _fresh(x) if isinstance(x, torch.Tensor) else x for k, x in a.items()}
    return a


_FAIL_ON_COMPILE = "fail_on_recompile"   # the settled path's dynamo stance (its error message names it)
_NEEDS_GRAPH = object()                  # _CompiledStage._cached: the call needs a graph compiled


class _CompiledStage:
    """One stage run through its compiled version; falls back to the eager one for good when dynamo
    cannot capture it whole (the error is raised while tracing, before anything ran)."""

    def __init__(self, owner: "Stages", name: str):
        self.owner, self.name = owner, name
        self.eager = _own().get(name) or getattr(bounce, name)
        self.fn = _compiled(name)
        from torch._inductor import metrics   # generated_kernel_count: the kernels of a graph (profile.py)

        self._metrics = metrics

    def __call__(self, *args, **kwargs):
        # The lane count N is the leading size of the first tensor argument (prim or key), or of the first
        # DI shading batch (the DI stages' surfaces).
        lanes = next((a.shape[0] if isinstance(a, torch.Tensor) else len(a) for a in args
                      if isinstance(a, torch.Tensor) or hasattr(a, "shading_rows")), None)
        if self.fn is self.eager or lanes is None or lanes < 2:
            return self.eager(*args, **kwargs)   # (N < 2: dynamo would specialise a graph on N = 0 / 1)
        if self.name in _QUERY:   # the intersector's id: an int of the graph, dynamic (one graph for every scene)
            kwargs = {**kwargs, "scene_id": args[0].intersector.id}
        # One graph per stage for every bounce, frame size and depth: fresh contiguous tensor
        # arguments (a copy of N values at most; the engine's compacted int64 lanes are columns of a
        # packed matrix, and dynamo guards on strides, offset and view-ness), the lane axis and
        # ``depth`` dynamic from the first compile (else a second graph when they first change), and
        # no duck sizing (a lane count equal to a table size, 64 BSDF table entries or the triangle
        # count, would specialise the graph on that equality).
        args = tuple(_fresh_all(a) for a in args)
        kwargs = {k: _fresh_all(v) for k, v in kwargs.items()}
        out = self._cached(args, kwargs) if self.owner.settled else _NEEDS_GRAPH
        if out is _NEEDS_GRAPH:
            out = self._marked(lanes, args, kwargs)
        if _profile.counting() and self.fn is not self.eager:
            _profile.note_compiled_call(_KERNELS.get(self.name, 0))
        return out

    def _cached(self, args, kwargs):
        """The settled path: every graph this renderer's frames need exists (a whole frame compiled nothing), so
        the cached graph runs without the lane marks and dynamo config patches of :meth:`_marked`, which matter
        only when dynamo compiles (about 5 % of a compiled 128x128 frame). A call that would compile raises
        under the :data:`_FAIL_ON_COMPILE` stance before anything ran: the stages are unsettled and
        :data:`_NEEDS_GRAPH` is returned, for the marked path (so that a new graph is dynamic in N too)."""
        try:
            with torch.compiler.set_stance(_FAIL_ON_COMPILE):
                return self.fn(*args, **kwargs)
        except RuntimeError as e:
            if _FAIL_ON_COMPILE not in str(e):   # (dynamo's message names the stance)
                raise
            self.owner.settled = False
            return _NEEDS_GRAPH

    def _marked(self, lanes: int, args, kwargs):
        """The call with the lane axes marked dynamic and dynamo's configs patched (it may compile a graph);
        a stage dynamo cannot capture falls back to eager for good. ``per_surface`` = k: the k N (or N / k)
        lanes of the light samples are lanes too, and so are the rows of a DI shading batch that the stage gathers
        from (``di_evaluate_rows``: m pairs of P pixels)."""
        k = int(kwargs.get("per_surface", 1))
        sizes = {lanes, lanes * k, lanes // k} if k > 1 else {lanes}
        sizes |= {len(a) for a in args if hasattr(a, "shading_rows")}
        if self.name in PASS_STAGES:   # (no shared table among their arguments: every leading axis is lanes, of up
            sizes = None               # to three counts, e.g. the P pixels and the 2 E shifted samples of a round)
        for a in (*args, *kwargs.values()):
            _mark_lanes(a, sizes)
        s0, n0 = _CompileClock.seconds, _CompileClock.count
        k0 = self._metrics.generated_kernel_count
        try:
            with torch.fx.experimental._config.patch(use_duck_shape=False), \
                    torch._dynamo.config.patch(recompile_limit=RECOMPILE_LIMIT), \
                    torch.compiler.config.patch(dynamic_sources="L['depth'],L['scene_id']"):
                out = self.fn(*args, **kwargs)
        except Exception as e:   # dynamo's Unsupported, a data-dependent guard, an inductor build failure
            self.fn = self.eager
            self.owner.eager_stages.add(self.name)
            warnings.warn(f"RenderConfig.compile: stage {self.name!r} runs eager, torch.compile cannot capture it "
                          f"as one graph here ({type(e).__name__}: {str(e).splitlines()[0][:160]})", stacklevel=3)
            out = self.eager(*args, **kwargs)
        if _CompileClock.count != n0:
            self.owner._charge(_CompileClock.seconds - s0, _CompileClock.count - n0)
            if self.fn is not self.eager:   # the kernels of the graph just made (inductor restores them on a cache hit)
                _KERNELS[self.name] = self._metrics.generated_kernel_count - k0
        return out


class Stages:
    """The bounce engine's stage functions for one renderer, eager or compiled (``RenderConfig.compile``).

    Attributes ``interaction``, ``shade``, ``emitter_hit``, ``sample_emitter``, ``sample_bsdf``
    have the signatures of the :mod:`.bounce` functions of the same names (the :data:`STAGES`
    compiled when on, the others always eager); ``sample_emitter_visible`` is NEE with its shadow rays
    in one stage (:func:`.bounce.sample_emitter_visible`: compiled, the graph holds the Embree query as the
    ``torch_restcv::occluded`` op). The bounce engine calls it when compiled (``on``); eager, it calls
    ``sample_emitter`` and then ``shadow_test``, which keeps the ``<site>.shadow`` timing;
    docs/performance.md gives what the fused stage gains. ``reconnect`` and ``replay_vertex`` are the
    hybrid shift's stages (:data:`SHIFT_STAGES`, the signatures of ``shift.hybrid._reconnect`` /
    ``_replay_vertex``), compiled when on with their ray queries inside the graph; ReSTIR DI's
    :data:`DI_STAGES` and ReSTIR PT's candidate stages :data:`CANDIDATE_STAGES` (``candidate_events``,
    ``candidate_scatter``: ``restir_pt.candidates.vertex_events`` / ``vertex_scatter``) likewise, and the whole
    vertex of ``pt`` and of ReSTIR PT's candidates (:data:`PT_STAGES` ``radiance_vertex``,
    :data:`CANDIDATE_VERTEX_STAGES` ``candidate_vertex``).

    Args:
        mode: ``off`` / ``on`` / ``auto`` (module docstring).
        timings: the render context's stage timings; compile seconds go to its ``compile`` key
            (``frame.stats["time.compile"]``).
    """

    def __init__(self, mode: str = "off", timings: dict | None = None):
        if mode not in COMPILE_MODES:
            raise ValueError(f"compile mode must be one of {COMPILE_MODES}, got {mode!r}")
        self.mode = mode
        self.timings = timings
        self.frames = 0                  # frames finished (end_frame calls)
        self.graphs = 0                  # graphs compiled during the current frame
        self.eager_stages: set[str] = set()
        self.on = False
        #: True once a whole frame compiled nothing: the stages then run their cached graphs unmarked
        #: (:class:`_CompiledStage`), until a call needs a new graph.
        self.settled = False
        self._use_eager()
        if mode == "on":
            self._use_compiled()

    @classmethod
    def eager(cls) -> "Stages":
        """The eager stages (the bounce module's functions themselves)."""
        return cls("off")

    def _use_eager(self) -> None:
        for name in ("interaction", "shade", "emitter_hit", "sample_emitter", "sample_bsdf", "sample_emitter_visible"):
            setattr(self, name, getattr(bounce, name))
        for name, fn in _own().items():
            setattr(self, name, fn)

    def _use_compiled(self) -> None:
        _CompileClock.install()
        for name in dict.fromkeys(STAGES + _QUERY + DI_STAGES + CANDIDATE_STAGES + PASS_STAGES):   # (_QUERY holds the vertex stages)
            setattr(self, name, _CompiledStage(self, name))
        self.on = True

    def _charge(self, seconds: float, graphs: int) -> None:
        """Book ``seconds`` of compilation (``graphs`` graphs) on the current frame."""
        self.graphs += graphs
        if self.timings is not None:
            self.timings["compile"] = self.timings.get("compile", 0.0) + seconds

    def end_frame(self) -> dict:
        """The frame's ``compile.*`` stats (none when ``off``); ``auto`` switches on from here when due."""
        self.frames += 1
        stats = {} if self.mode == "off" else {"compile.on": self.on, "compile.graphs": self.graphs,
                                               "compile.eager": sorted(self.eager_stages)}
        self.settled = self.on and self.graphs == 0
        self.graphs = 0
        if self.mode == "auto" and not self.on and self.frames >= AUTO_AFTER_FRAMES:
            self._use_compiled()
        return stats
