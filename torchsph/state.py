"""Particle state: a small dataclass of tensors.

Schemes take a state and return a new one (``state.replace(...)``); nothing here holds
hyperparameters. All per-particle tensors share one device; float fields share one dtype.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import torch

FLUID = 0
WALL = 1
KIND_NAMES = {FLUID: "fluid", WALL: "wall"}


@dataclass
class ParticleState:
    """Particle fields (SI units). N particles in ``dim`` dimensions.

    Attributes:
        x: positions, (N, dim) [m].
        v: velocities, (N, dim) [m/s].
        p: pressure, (N,) [Pa].
        rho: density, (N,) [kg/m^3].
        m: mass, (N,) [kg]; particle volume is ``m / rho``.
        kind: (N,) int8, ``FLUID`` = 0 or ``WALL`` = 1.
        id: (N,) int64 global particle id (stable across reorderings and ranks).
        t: simulated time [s] (python float; a host scalar, not a tensor).
        extra: optional per-particle fields a scheme or scene carries between steps, e.g.
            the previous accelerations of a kick-drift-kick integrator or the wall velocity.
            Only what the scene needs is present.
    """

    x: torch.Tensor
    v: torch.Tensor
    p: torch.Tensor
    rho: torch.Tensor
    m: torch.Tensor
    kind: torch.Tensor
    id: torch.Tensor
    t: float = 0.0
    extra: dict[str, torch.Tensor] = field(default_factory=dict)

    # ------------------------------------------------------------------ basic properties
    @property
    def n(self) -> int:
        return int(self.x.shape[0])

    @property
    def dim(self) -> int:
        return int(self.x.shape[1])

    @property
    def device(self) -> torch.device:
        return self.x.device

    @property
    def dtype(self) -> torch.dtype:
        return self.x.dtype

    @property
    def volume(self) -> torch.Tensor:
        """Particle volume V = m / rho, (N,) [m^dim]."""
        return self.m / self.rho

    @property
    def fluid(self) -> torch.Tensor:
        """Boolean mask of fluid particles, (N,)."""
        return self.kind == FLUID

    @property
    def wall(self) -> torch.Tensor:
        """Boolean mask of wall particles, (N,)."""
        return self.kind == WALL

    # ------------------------------------------------------------------ functional updates
    def replace(self, **changes) -> ParticleState:
        """A new state with the given fields replaced (tensors are not copied)."""
        return dataclasses.replace(self, **changes)

    def with_extra(self, **fields: torch.Tensor) -> ParticleState:
        """A new state whose ``extra`` dict has ``fields`` added or replaced."""
        extra = dict(self.extra)
        extra.update(fields)
        return dataclasses.replace(self, extra=extra)

    def tensors(self) -> dict[str, torch.Tensor]:
        """All per-particle tensors by name (``extra`` fields prefixed with ``extra.``)."""
        out = {k: getattr(self, k) for k in ("x", "v", "p", "rho", "m", "kind", "id")}
        out.update({f"extra.{k}": v for k, v in self.extra.items()})
        return out

    def permute(self, order: torch.Tensor) -> ParticleState:
        """Reorder all particles by the index tensor ``order`` (N,)."""
        return ParticleState(
            x=self.x[order],
            v=self.v[order],
            p=self.p[order],
            rho=self.rho[order],
            m=self.m[order],
            kind=self.kind[order],
            id=self.id[order],
            t=self.t,
            extra={k: v[order] for k, v in self.extra.items()},
        )

    def select(self, mask: torch.Tensor) -> ParticleState:
        """The particles where ``mask`` (N,) bool is true (or an index tensor)."""
        return self.permute(mask)

    def to(self, device=None, dtype: torch.dtype | None = None) -> ParticleState:
        """Move to ``device`` and cast float fields to ``dtype`` (ints keep their type)."""

        def conv(t: torch.Tensor) -> torch.Tensor:
            if t.is_floating_point() and dtype is not None:
                return t.to(device=device, dtype=dtype)
            return t.to(device=device)

        return ParticleState(
            x=conv(self.x),
            v=conv(self.v),
            p=conv(self.p),
            rho=conv(self.rho),
            m=conv(self.m),
            kind=self.kind.to(device=device),
            id=self.id.to(device=device),
            t=self.t,
            extra={k: conv(v) for k, v in self.extra.items()},
        )

    def sorted_by_id(self) -> ParticleState:
        """The same particles ordered by global id (for comparisons across runs/ranks)."""
        return self.permute(torch.argsort(self.id))

    def check(self) -> None:
        """Raise ValueError if shapes, dtypes or devices are inconsistent."""
        n, d = self.x.shape if self.x.dim() == 2 else (None, None)
        if n is None or d not in (2, 3):
            raise ValueError(f"state.x must have shape (N, 2) or (N, 3), got {tuple(self.x.shape)}")
        for name, t in self.tensors().items():
            if t.shape[0] != n:
                raise ValueError(f"state.{name} has {t.shape[0]} rows, expected N = {n}")
            if t.device != self.x.device:
                raise ValueError(f"state.{name} is on {t.device}, state.x on {self.x.device}")
        if self.v.shape != self.x.shape:
            raise ValueError(
                f"state.v shape {tuple(self.v.shape)} != state.x shape {tuple(self.x.shape)}"
            )
        for name in ("p", "rho", "m"):
            t = getattr(self, name)
            if t.dim() != 1:
                raise ValueError(f"state.{name} must be 1-D (N,), got {tuple(t.shape)}")
            if t.dtype != self.x.dtype:
                raise ValueError(f"state.{name} dtype {t.dtype} != state.x dtype {self.x.dtype}")


def make_state(
    x: torch.Tensor,
    *,
    rho0: float,
    dx: float,
    kind: torch.Tensor | None = None,
    v: torch.Tensor | None = None,
    p: torch.Tensor | None = None,
    id_offset: int = 0,
) -> ParticleState:
    """A state on a lattice of spacing ``dx`` [m]: mass = rho0 dx^dim, density rho0.

    Args:
        x: (N, dim) positions [m]; defines device and dtype.
        rho0: reference density [kg/m^3].
        dx: particle spacing [m].
        kind: (N,) kinds, default all fluid.
        v: (N, dim) velocities, default 0. p: (N,) pressure, default 0.
        id_offset: first global id.
    """
    n, dim = x.shape
    dev, dt = x.device, x.dtype
    return ParticleState(
        x=x,
        v=torch.zeros_like(x) if v is None else v.to(device=dev, dtype=dt),
        p=torch.zeros(n, device=dev, dtype=dt) if p is None else p.to(device=dev, dtype=dt),
        rho=torch.full((n,), rho0, device=dev, dtype=dt),
        m=torch.full((n,), rho0 * dx**dim, device=dev, dtype=dt),
        kind=(
            torch.zeros(n, dtype=torch.int8, device=dev)
            if kind is None
            else kind.to(dev, torch.int8)
        ),
        id=torch.arange(id_offset, id_offset + n, device=dev, dtype=torch.int64),
    )
