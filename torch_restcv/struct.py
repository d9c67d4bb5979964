"""Struct-of-tensors: dataclasses whose tensor fields share a leading lane axis (N, ...).

:class:`TensorStruct` is the one home of the plumbing such a batch needs (rows, per-lane select, in-place
scatter, clone, device moves), for every batch type of the renderer: path samples and V-buffers
(:mod:`torch_restcv.shift.sample`), surface interactions (:mod:`torch_restcv.tracing.surface`) and the
reservoirs (:mod:`torch_restcv.reservoir`). A field may be a tensor, a dict of tensors (a payload), another
struct, or None (absent); fields named in ``_meta`` are not per lane and are copied as they are.
"""
from __future__ import annotations

from dataclasses import fields
from typing import Callable, ClassVar

import torch

__all__ = ["TensorStruct", "take", "pick_rows"]


def take(t: torch.Tensor, idx) -> torch.Tensor:
    """Rows ``idx`` of ``t``: ``index_select`` for a 1-D int64 index tensor (several times cheaper on the
    CPU than advanced indexing, same values), else ``t[idx]`` (boolean mask, slice)."""
    if isinstance(idx, torch.Tensor) and idx.dtype == torch.int64 and idx.dim() == 1:
        return t.index_select(0, idx)
    return t[idx]


def _apply(v, fn: Callable):
    if v is None:
        return None
    if isinstance(v, torch.Tensor):
        return fn(v)
    if isinstance(v, dict):
        return {k: _apply(x, fn) for k, x in v.items()}
    return v.map(fn)


def pick_rows(mask: torch.Tensor, a, b):
    """Per lane ``a`` where ``mask`` (N,) else ``b`` (tensors, dicts with the same keys, structs, None)."""
    if a is None:
        return None
    if isinstance(a, torch.Tensor):
        return torch.where(mask.reshape(mask.shape + (1,) * (a.dim() - 1)), a, b)
    if isinstance(a, dict):
        if a.keys() != b.keys():
            raise ValueError(f"payload keys differ: {sorted(a)} vs {sorted(b)}")
        return {k: pick_rows(mask, a[k], b[k]) for k in a}
    return a.where(mask, b)


class TensorStruct:
    """Mixin for a dataclass of per-lane fields (see the module docstring)."""

    #: Fields that are not per lane (copied unchanged by :meth:`map`, ignored by the others).
    _meta: ClassVar[tuple[str, ...]] = ()

    def map(self, fn: Callable[[torch.Tensor], torch.Tensor]):
        """A struct of the same type with ``fn`` applied to every per-lane tensor."""
        return type(self)(**{f.name: getattr(self, f.name) if f.name in self._meta else _apply(getattr(self, f.name), fn)
                             for f in fields(self)})

    def __getitem__(self, idx):
        """Lanes ``idx``: an int64 index tensor, a boolean mask or a slice."""
        return self.map(lambda t: take(t, idx))

    def __len__(self) -> int:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, torch.Tensor) and f.name not in self._meta:
                return v.shape[0]
        raise TypeError(f"{type(self).__name__} has no tensor field")

    def where(self, mask: torch.Tensor, other):
        """Per lane ``self`` where ``mask`` (N,) else ``other`` (``torch.where`` order)."""
        return type(self)(**{f.name: getattr(self, f.name) if f.name in self._meta
                             else pick_rows(mask, getattr(self, f.name), getattr(other, f.name)) for f in fields(self)})

    def scatter_(self, idx: torch.Tensor, src) -> None:
        """In place: lanes ``idx`` (M,) take ``src``'s (M lanes) values (cast to this struct's dtypes)."""
        def put(dst, s):
            if dst is None:
                return
            if isinstance(dst, dict):
                for k in dst:
                    put(dst[k], s[k])
            elif isinstance(dst, torch.Tensor):
                if idx.dtype == torch.int64:   # index_copy_: much cheaper than index_put_ on CPU
                    dst.index_copy_(0, idx, s.to(dst.dtype))
                else:
                    dst[idx] = s.to(dst.dtype)
            else:
                dst.scatter_(idx, s)
        for f in fields(self):
            if f.name not in self._meta:
                put(getattr(self, f.name), getattr(src, f.name))

    @classmethod
    def cat(cls, parts: list):
        """The lanes of ``parts`` (structs of this type, the same fields present) one after another."""
        def join(vs):
            if vs[0] is None:
                return None
            if isinstance(vs[0], torch.Tensor):
                return torch.cat(vs)
            if isinstance(vs[0], dict):
                return {k: join([v[k] for v in vs]) for k in vs[0]}
            return type(vs[0]).cat(vs)
        first = parts[0]
        return cls(**{f.name: getattr(first, f.name) if f.name in cls._meta else join([getattr(p, f.name) for p in parts])
                      for f in fields(first)})

    def clone(self):
        return self.map(lambda t: t.clone())

    def to(self, device):
        return self.map(lambda t: t.to(device))
