"""Packing the per-particle tensors of a :class:`~torchsph.state.ParticleState` into message
buffers: one float (n, kf) and one int64 (n, ki) buffer per state, so that a migration, halo
exchange or gather sends one message per buffer; and the gather of such buffers onto one rank.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.distributed as dist

from ..state import ParticleState

CORE_F = ("x", "v", "p", "rho", "m")
CORE_I = ("kind", "id")

_DTYPES = {
    str(t): t
    for t in (
        torch.float16,
        torch.bfloat16,
        torch.float32,
        torch.float64,
        torch.int8,
        torch.int16,
        torch.int32,
        torch.int64,
        torch.bool,
    )
}


@dataclass
class Field:
    """One packed tensor: its state name ("x", ..., or "extra.<key>"), per-particle shape
    ``tail``, dtype and width (columns in its buffer, ``prod(tail)``)."""

    name: str
    tail: tuple[int, ...]
    dtype: torch.dtype
    width: int


class Packer:
    """Packs the per-particle tensors of a state into one float (n, kf) and one int64 (n, ki)
    buffer (one message per buffer) and back."""

    def __init__(self, state: ParticleState):
        self.f: list[Field] = []
        self.i: list[Field] = []
        for name, t in state.tensors().items():
            tail = tuple(t.shape[1:])
            fl = Field(name, tail, t.dtype, math.prod(tail) if tail else 1)
            (self.f if t.is_floating_point() else self.i).append(fl)
        self.kf = sum(f.width for f in self.f)
        self.ki = sum(f.width for f in self.i)
        self.key = tuple((f.name, f.tail, f.dtype) for f in self.f + self.i)
        self.dtype = state.dtype

    @staticmethod
    def _get(state, name):
        return state.extra[name[6:]] if name.startswith("extra.") else getattr(state, name)

    def _pack(self, state, fields, rows, dtype) -> torch.Tensor:
        """(n or len(rows), k) buffer of ``fields`` of the state, each flattened per particle."""
        cols = []
        for f in fields:
            t = self._get(state, f.name)
            if rows is not None:
                t = t[rows]
            cols.append(t.reshape(t.shape[0], -1).to(dtype))
        n = state.n if rows is None else int(rows.numel())
        return torch.cat(cols, 1) if cols else torch.zeros(n, 0, dtype=dtype, device=state.x.device)

    def pack_f(self, state, rows=None) -> torch.Tensor:
        """(n or len(rows), kf) float buffer of the state's float tensors (in ``state.dtype``)."""
        return self._pack(state, self.f, rows, self.dtype)

    def pack_i(self, state, rows=None) -> torch.Tensor:
        """(n or len(rows), ki) int64 buffer of the state's integer and bool tensors."""
        return self._pack(state, self.i, rows, torch.int64)

    def unpack(self, F: torch.Tensor, I: torch.Tensor, t: float) -> ParticleState:
        """The state held by a float buffer F (m, kf) and an int buffer I (m, ki) at time t."""
        vals = {}
        o = 0
        for f in self.f:
            vals[f.name] = F[:, o : o + f.width].reshape(F.shape[0], *f.tail).to(f.dtype)
            o += f.width
        o = 0
        for f in self.i:
            vals[f.name] = I[:, o : o + f.width].reshape(I.shape[0], *f.tail).to(f.dtype)
            o += f.width
        extra = {k[6:]: v for k, v in vals.items() if k.startswith("extra.")}
        core = {k: vals[k] for k in (*CORE_F, *CORE_I)}
        return ParticleState(**core, t=t, extra=extra)


def cat_states(a: ParticleState, b: ParticleState) -> ParticleState:
    """The rows of ``a`` followed by those of ``b`` (same fields), at a's time."""
    return ParticleState(
        **{k: torch.cat([getattr(a, k), getattr(b, k)]) for k in (*CORE_F, *CORE_I)},
        t=a.t,
        extra={k: torch.cat([a.extra[k], b.extra[k]]) for k in a.extra},
    )


def empty_extra(layout, device) -> dict[str, torch.Tensor]:
    """Zero-row ``extra`` tensors for a layout ((key, tail, str(dtype)), ...)."""
    return {k: torch.zeros((0, *tail), dtype=_DTYPES[d], device=device) for k, tail, d in layout}


def gather_buffers(bufs, *, rank: int, world: int, dst: int, group=None):
    """Gather per-rank row buffers (each (n_rank, k_b)) onto rank ``dst``: the list of the
    concatenated buffers (rows of rank 0, then 1, ...) on ``dst``, ``None`` elsewhere.
    Counts travel with one ``all_gather``, the buffers padded to the largest count."""
    n = torch.tensor([bufs[0].shape[0]], dtype=torch.int64, device=bufs[0].device)
    ns = [torch.zeros_like(n) for _ in range(world)]
    dist.all_gather(ns, n, group=group)
    ns = [int(v) for v in ns]
    m = max(ns)
    out = []
    for buf in bufs:
        pad = buf.new_zeros((m, buf.shape[1]))
        pad[: buf.shape[0]] = buf
        lst = [torch.zeros_like(pad) for _ in range(world)] if rank == dst else None
        dist.gather(pad, lst, dst=dst, group=group)
        out.append(lst)
    if rank != dst:
        return None
    return [torch.cat([b[:k] for b, k in zip(lst, ns)]) for lst in out]
