"""Lane split: a graph pass that gives the compiled stages' 3-vector arithmetic loops over the lanes.

Our stages are written over row-major lane tensors: an (N, 3) position, normal or colour per lane, mixed with
(N,) lane values (kornia's convention, and the only one torch's eager kernels are fast in). Inductor's C++
backend vectorises the innermost axis of a loop nest. For an (N, 3) tensor that axis has length 3: the loops
ran lane by lane, each step a vector of 8 floats of which 3 were used, or scalar where a loop also loaded with
stride 3 (docs/performance.md, "The lane split"). Writing every stage over separate x, y, z lane tensors would
fix that and rewrite all vector code of the package.

This pass does the rewrite on the graph instead, after inductor has lowered a stage to aten ops (its
``post_grad_custom_pre_pass`` hook), so the stages' Python stays as it is. A tensor whose last axis is small and
static (at most :data:`MAX_COMPONENTS`, e.g. the 3 of an (N, 3) vector) is split into its components, each a
tensor of the remaining shape ((N,) lanes), and every op that has a component-wise meaning is applied to the
components:

- pointwise ops (``torch.Tag.pointwise``: arithmetic, comparisons, ``where``, casts, ...): once per component,
  the other operands broadcast as before (a trailing axis of 1 or none: the same operand for every component);
- reductions over the last axis (``sum``, ``amax``, ``amin``, ``any``, ``all``): a chain of the binary op over the
  components, ``(c0 + c1) + c2`` (the order inductor's loop sums in); reductions over other axes: per component;
- ``select`` / ``slice`` / ``unsqueeze`` / ``squeeze`` / ``expand`` / ``cat`` on the last axis: lists of
  components; on other axes: per component;
- row gathers (``index`` on the leading axes, ``index_select``): one gather per component, each reading the
  column of the table it needs.

A split tensor that reaches an op the pass does not know (a matrix product, a reshape, a graph output) is
stacked back there (``cat`` of the components), so the graph stays correct whatever it holds; a graph input is
read per component (``select``: a view). The arithmetic then runs on (N,) tensors, whose loops inductor
vectorises over the lanes, 8 lanes a step. The graph's inputs stay (N, 3) rows, read with stride 3, and so do
the gathers from the scene's tables; inductor's tiling heuristic keeps some of those loops scalar. Turning it off
as well (``cpp.enable_tiling_heuristics``) vectorised them: 3x on a stand-in of the reconnection's geometry
against 1.2x with the heuristic on, but on whole frames 1.36x instead of 1.31x for ``pt`` and 1.11x instead of
1.12x for ``restir_pt``, at twice the compile time; so it stays on.

Each new node gets its ``meta["val"]`` from the op run on the fake tensors of its inputs, as inductor's own passes
do. The pass only touches graphs on the CPU (Triton on CUDA vectorises over the lanes already). It changes the
order of no sum and the operands of no op, so compiled stages give the bits of the unsplit graph up to the
reassociation inductor itself may do; they agree with eager to float rounding, as before.
"""
from __future__ import annotations

import collections
import operator

import torch
from torch._inductor.custom_graph_pass import CustomGraphPass, get_hash_for_files

__all__ = ["LaneSplit", "split_lanes", "split_eager", "MAX_COMPONENTS", "inductor_options", "WHOLE_USES"]

aten = torch.ops.aten
prims = torch.ops.prims

#: Largest static last axis the pass splits: 3-vectors, RGB, (N, 2) barycentrics and uv, (N, 4) rows. Wider
#: rows (a material table's 47 packed columns) stay whole: their gathers are one row read each, and their
#: columns, once sliced out, are split where they are used.
MAX_COMPONENTS = 4

#: What stacked split tensors back in this process, by the op that used them whole (``"output"``: a graph's
#: result): a count per compiled graph, for profiles (docs/performance.md, "The lane split").
WHOLE_USES: collections.Counter = collections.Counter()

# Reductions over the last axis -> the binary op that chains the components.
_CHAIN = {aten.sum.dim_IntList: aten.add.Tensor, aten.amax.default: aten.maximum.default,
          aten.amin.default: aten.minimum.default, aten.any.dim: aten.logical_or.default,
          aten.all.dim: aten.logical_and.default, aten.any.dims: aten.logical_or.default,
          aten.all.dims: aten.logical_and.default}


def inductor_options() -> dict:
    """``torch.compile`` options of the compiled stages: the pass as inductor's post-grad hook."""
    return {"post_grad_custom_pre_pass": LaneSplit()}


def split_eager(gm: torch.fx.GraphModule, example_inputs):
    """A ``torch.compile`` backend that lowers a graph to aten with inductor's decompositions (AOT autograd), runs
    the lane split on it (strict: a rule that fails raises instead of leaving the graph whole), and runs the
    result op by op, without generating code. It always splits, whatever :data:`compiled.LANE_SPLIT` says.

    What the tests use to check the pass on the real stages' graphs (multi-kind BSDF dispatch, every light) at
    the cost of tracing: inductor's C++ code generation of those graphs takes minutes each on a cold cache.
    The values are those of the split aten graph run eagerly; inductor's joint-graph and other post-grad passes
    and its reassociation are not in them (the tests that compile with inductor check those)."""
    from torch._dynamo.backends.common import aot_autograd
    from torch._functorch.aot_autograd import make_boxed_func
    from torch._inductor.decomposition import select_decomp_table

    def forward(fx: torch.fx.GraphModule, _inputs):
        split_lanes(fx.graph, strict=True)
        fx.recompile()
        return make_boxed_func(fx.forward)

    return aot_autograd(fw_compiler=forward, decompositions=select_decomp_table())(gm, example_inputs)


class LaneSplit(CustomGraphPass):
    """The pass as inductor's ``post_grad_custom_pre_pass`` (its uuid keys inductor's on-disk cache)."""

    def __call__(self, graph: torch.fx.Graph) -> None:
        split_lanes(graph)

    def uuid(self):
        return get_hash_for_files((__file__,))


def _val(a):
    return a.meta.get("val") if isinstance(a, torch.fx.Node) else None


def _is_tensor(v) -> bool:
    return isinstance(v, torch.Tensor)


def _static(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _splittable(v) -> bool:
    """A tensor value whose last axis the pass splits: at least 2-d, last axis static and small, real."""
    return (_is_tensor(v) and v.dim() >= 2 and _static(v.shape[-1]) and 1 <= v.shape[-1] <= MAX_COMPONENTS
            and not v.dtype.is_complex)


class _Splitter:
    """One pass over a graph. ``parts[n]``: the component nodes of split node n (a list; one component for a
    trailing axis of 1, which broadcasts); ``alias[n]``: the new node that replaces n (a component picked by a
    ``select``, a reduction's chain)."""

    def __init__(self, graph: torch.fx.Graph, fake_mode):
        self.graph = graph
        self.fake_mode = fake_mode
        self.parts: dict = {}
        self.alias: dict = {}
        self.unbound: dict = {}   # unbind node of a split tensor's last axis -> its components
        self._columns: dict = {}
        self.current = None       # the node being rewritten

    # -- building nodes ------------------------------------------------------------------------------------
    def call(self, target, args, kwargs=None):
        """A new node ``target(*args, **kwargs)`` at the insert point, with its fake value."""
        kwargs = kwargs or {}
        node = self.graph.call_function(target, tuple(args), kwargs)
        fake_args = torch.fx.node.map_arg(args, lambda a: a.meta["val"])
        fake_kwargs = torch.fx.node.map_arg(kwargs, lambda a: a.meta["val"])
        with self.fake_mode:
            node.meta["val"] = target(*fake_args, **fake_kwargs)
        return node

    def resolve(self, a):
        """Argument ``a`` with the replacements made so far (nested lists of arguments too)."""
        if isinstance(a, (list, tuple)):
            return type(a)(self.resolve(x) for x in a)
        return self.alias.get(a, a) if isinstance(a, torch.fx.Node) else a

    def components(self, a) -> list:
        """The components of ``a`` (split or not) along its last axis."""
        if a in self.parts:
            return self.parts[a]
        return [self.column(a, k) for k in range(_val(a).shape[-1])]

    def column(self, a, k: int):
        """``a[..., k]`` of an unsplit node, one ``select`` view per (node, k) put right after the node."""
        key = (a, k)
        if key not in self._columns:
            with self.graph.inserting_after(a):
                self._columns[key] = self.call(aten.select.int, (a, -1, k))
        return self._columns[key]

    def component(self, a, k: int, width: int):
        """Component k of operand ``a`` broadcast against a last axis of ``width`` (non-tensors and 0-d tensors
        as they are; a trailing axis of 1 broadcasts)."""
        v = _val(a)
        if not _is_tensor(v) or v.dim() == 0:
            return a
        if a in self.parts:
            p = self.parts[a]
            return p[0] if len(p) == 1 else p[k]
        return self.column(a, 0 if v.shape[-1] == 1 else k)

    def broadcasts(self, a, width: int, out_dim: int) -> bool:
        v = _val(a)
        if not _is_tensor(v) or v.dim() == 0:
            return True
        if v.dim() > out_dim:
            return False
        if a in self.parts:
            return len(self.parts[a]) in (1, width)
        return _static(v.shape[-1]) and v.shape[-1] in (1, width)

    # -- the rules -------------------------------------------------------------------------------------------
    def rewrite(self, node):
        """The split form of ``node`` (a list of components, or one node that replaces it), or None."""
        t = node.target
        args, kwargs = self.resolve(node.args), self.resolve(dict(node.kwargs))
        if t is operator.getitem and args[0] in self.unbound:   # one piece of an unbind of the last axis
            return self.unbound[args[0]][args[1]]
        if not isinstance(t, torch._ops.OpOverload) or t._schema.is_mutable:
            return None
        v = _val(node)
        if torch.Tag.pointwise in t.tags:
            return self._pointwise(t, args, kwargs, v)
        if t in _CHAIN:
            return self._reduction(t, args, kwargs, v)
        rule = _RULES.get(t)
        return rule(self, args, kwargs, v) if rule is not None else None

    def _pointwise(self, t, args, kwargs, v):
        if not _splittable(v):
            return None
        width = v.shape[-1]
        operands = [a for a in list(args) + list(kwargs.values()) if isinstance(a, torch.fx.Node)]
        if not all(self.broadcasts(a, width, v.dim()) for a in operands):
            return None
        return [self.call(t, [self.component(a, k, width) for a in args],
                          {name: self.component(a, k, width) for name, a in kwargs.items()})
                for k in range(width)]

    def _reduction(self, t, args, kwargs, v):
        x = args[0]
        xv = _val(x)
        if not _splittable(xv) or not _is_tensor(v):
            return None
        dims = args[1] if len(args) > 1 else kwargs.get("dim")
        keepdim = args[2] if len(args) > 2 else kwargs.get("keepdim", False)
        extra = {k: a for k, a in kwargs.items() if k not in ("dim", "keepdim")}
        single = t in (aten.any.dim, aten.all.dim)
        if dims is None or (not single and len(dims) == 0):   # [] reduces every axis
            return None
        dims = sorted({d % xv.dim() for d in ([dims] if single else dims)})
        last = xv.dim() - 1
        parts = self.components(x)
        if dims == [last]:
            # The chain runs in the result's dtype (a sum of bools or int32 is int64, any / all are logical), and
            # a reduction over an axis of 1 is a copy in that dtype.
            logical = t not in (aten.sum.dim_IntList, aten.amax.default, aten.amin.default)
            dtype = torch.bool if logical else v.dtype
            parts = [c if _val(c).dtype == dtype else
                     self.call(aten.ne.Scalar, (c, 0)) if logical else
                     self.call(prims.convert_element_type.default, (c, dtype)) for c in parts]
            out = parts[0]
            for c in parts[1:]:
                out = self.call(_CHAIN[t], (out, c))
            if _val(out).dtype != v.dtype:
                out = self.call(prims.convert_element_type.default, (out, v.dtype))
            elif len(parts) == 1:
                out = self.call(aten.clone.default, (out,))
            return [out] if keepdim else out
        if last in dims or x not in self.parts:
            return None
        dim_arg = dims[0] if single else dims
        return [self.call(t, (c, dim_arg, keepdim), extra) for c in parts]


def _select(s: _Splitter, args, kwargs, v):
    x, dim, index = args
    xv = _val(x)
    if not _splittable(xv) or x not in s.parts:
        return None
    dim %= xv.dim()
    if dim == xv.dim() - 1:
        p = s.parts[x]
        return p[0] if len(p) == 1 else p[index % len(p)]
    return [s.call(aten.select.int, (c, dim, index)) for c in s.parts[x]]


def _slice(s: _Splitter, args, kwargs, v):
    x = args[0]
    xv = _val(x)
    if not _splittable(xv) or x not in s.parts or kwargs:
        return None
    dim = (args[1] if len(args) > 1 else 0) % xv.dim()
    if dim == xv.dim() - 1:
        start, end = (args[2] if len(args) > 2 else None), (args[3] if len(args) > 3 else None)
        step = args[4] if len(args) > 4 else 1
        if not all(a is None or _static(a) for a in (start, end, step)):
            return None
        picked = s.parts[x][slice(start, end, step)]
        return picked if picked and len(picked) == v.shape[-1] else None
    return [s.call(aten.slice.Tensor, (c, dim) + tuple(args[2:])) for c in s.parts[x]]


def _unsqueeze(s: _Splitter, args, kwargs, v):
    x, dim = args
    xv = _val(x)
    dim %= v.dim()
    if dim == v.dim() - 1:   # a new trailing axis of 1: x itself is the one component
        return [x] if _is_tensor(xv) and xv.dim() >= 1 and x not in s.parts else None
    if x in s.parts:
        return [s.call(aten.unsqueeze.default, (c, dim)) for c in s.parts[x]]
    return None


def _squeeze(s: _Splitter, args, kwargs, v):
    x = args[0]
    dims = args[1] if len(args) > 1 else None
    if x not in s.parts or len(s.parts[x]) != 1 or dims is None:
        return None
    dims = [dims] if isinstance(dims, int) else list(dims)
    last = _val(x).dim() - 1
    if [d % (last + 1) for d in dims] == [last]:
        return s.parts[x][0]
    return None


def _expand(s: _Splitter, args, kwargs, v):
    x = args[0]
    if x not in s.parts or not _splittable(v) or kwargs:
        return None
    width, parts = v.shape[-1], s.parts[x]
    if len(parts) not in (1, width):
        return None
    # The op's own sizes without the last (ints, -1 or the graph's size nodes): never the fake values' symbolic
    # sizes, which are no graph values, and comparing them would add guards.
    sizes = list(args[1])[:-1]
    expanded = [s.call(aten.expand.default, (c, sizes)) for c in parts]
    return expanded * width if len(parts) == 1 else expanded


def _cat(s: _Splitter, args, kwargs, v):
    tensors = args[0]
    dim = args[1] if len(args) > 1 else kwargs.get("dim", 0)
    if not _splittable(v) or dim % v.dim() != v.dim() - 1 or not any(a in s.parts for a in tensors):
        return None
    if not all(_is_tensor(_val(a)) and _val(a).dim() == v.dim() and _static(_val(a).shape[-1]) for a in tensors):
        return None
    out = []
    for a in tensors:   # cat needs equal leading shapes, so the components have them too
        out.extend(s.components(a))
    return out


def _reshape(s: _Splitter, args, kwargs, v):
    """A reshape that keeps the last axis (leading axes merged or split) is one per component; one of a tensor whose
    last axis is 1 is that of its one component, which holds the same values in the same order."""
    x, shape = args[0], list(args[1])
    if x not in s.parts or kwargs or not _is_tensor(v):
        return None
    parts = s.parts[x]
    keeps_last = v.dim() >= 1 and _static(v.shape[-1]) and v.shape[-1] == len(parts) and len(shape) >= 1
    if len(parts) == 1 and not keeps_last:
        return s.call(aten.reshape.default, (parts[0], shape))
    if keeps_last:
        return [s.call(aten.reshape.default, (c, shape[:-1])) for c in parts]
    return None


def _unbind(s: _Splitter, args, kwargs, v):
    """``unbind`` of the last axis: its pieces (``getitem`` of the node) are the components."""
    x = args[0]
    dim = args[1] if len(args) > 1 else kwargs.get("dim", 0)
    if x in s.parts and dim % _val(x).dim() == _val(x).dim() - 1 and len(s.parts[x]) == _val(x).shape[-1]:
        s.unbound[s.current] = s.parts[x]
    return None


def _clone(s: _Splitter, args, kwargs, v):
    x = args[0]
    return list(s.parts[x]) if x in s.parts and not kwargs else None


def _index(s: _Splitter, args, kwargs, v):
    """``x[i0, i1, ...]`` with index tensors on leading axes only: one gather per column of x."""
    x, indices = args
    xv = _val(x)
    if (not _splittable(v) or not _is_tensor(xv) or len(indices) >= xv.dim() or any(i is None for i in indices)
            or not _static(xv.shape[-1]) or xv.shape[-1] != v.shape[-1]):
        return None
    return [s.call(aten.index.Tensor, (c, indices)) for c in s.components(x)]


def _index_select(s: _Splitter, args, kwargs, v):
    x, dim, index = args
    xv = _val(x)
    if not _splittable(v) or dim % xv.dim() == xv.dim() - 1:
        return None
    return [s.call(aten.index_select.default, (c, dim % xv.dim(), index)) for c in s.components(x)]


_RULES = {aten.select.int: _select, aten.slice.Tensor: _slice, aten.unsqueeze.default: _unsqueeze,
          aten.squeeze.dim: _squeeze, aten.squeeze.dims: _squeeze, aten.expand.default: _expand,
          aten.cat.default: _cat, aten.clone.default: _clone, aten.alias.default: _clone,
          aten.index.Tensor: _index, aten.index_select.default: _index_select, aten.reshape.default: _reshape,
          aten.view.default: _reshape, aten._unsafe_view.default: _reshape, aten.unbind.int: _unbind}


def _fake_mode(graph: torch.fx.Graph):
    """The fake mode of the graph's values, or None where the graph is not all on the CPU."""
    mode = None
    for n in graph.nodes:
        v = _val(n)
        if _is_tensor(v):
            if v.device.type != "cpu":
                return None
            mode = mode or getattr(v, "fake_mode", None)
    return mode


def split_lanes(graph: torch.fx.Graph, strict: bool = False) -> None:
    """Split the small last axes of ``graph``'s tensors (in place; see the module docstring). A graph with a value
    off the CPU is left as it is, and so is the whole graph when a rule fails: the new nodes are dropped unused
    (``strict``: the failure is raised instead, what the tests' :func:`split_eager` wants)."""
    fake_mode = _fake_mode(graph)
    if fake_mode is None:
        return
    s = _Splitter(graph, fake_mode)
    try:
        for node in list(graph.nodes):
            if node.op != "call_function":
                continue
            s.current = node
            with graph.inserting_before(node):
                out = s.rewrite(node)
            if isinstance(out, list):
                s.parts[node] = out
            elif out is not None:
                s.alias[node] = out
    except Exception:   # leave the graph whole: nothing uses the new nodes yet
        if strict:
            raise
        graph.eliminate_dead_code()
        return
    for node, new in s.alias.items():
        node.replace_all_uses_with(new)
    order = {n: i for i, n in enumerate(graph.nodes)}

    def whole_use(user) -> bool:   # a user the pass did not rewrite (a rewritten one is dead code now)
        if user in s.unbound:
            return not all(piece in s.alias for piece in user.users)
        return user not in s.parts and user not in s.alias

    for node, parts in s.parts.items():
        users = [u for u in node.users if whole_use(u)]
        if not users:
            continue
        WHOLE_USES.update(str(u.target) for u in users)
        # An op the pass does not split uses node whole: stack the components back right before its first use.
        with graph.inserting_before(min(users, key=order.__getitem__)):
            columns = [s.call(aten.unsqueeze.default, (c, -1)) for c in parts]
            whole = s.call(aten.cat.default, (columns, -1)) if len(columns) > 1 else columns[0]
        node.replace_all_uses_with(whole, delete_user_cb=whole_use)
    graph.eliminate_dead_code()
    graph.lint()
