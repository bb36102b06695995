"""Free-surface detection for incompressible schemes (Dirichlet p = 0 on the marked particles).

Two criteria, both one pass over the pair list:

- ``divergence``: the position divergence div r_i = -sum_j V_j r_ij . gradW_ij, which is d
  (the dimension) in a full support and drops towards d/2 at a flat surface (Lee et al. 2008,
  J. Comput. Phys. 227:8417). Marked when div r_i < ``threshold`` (default 1.75 in 2D, 2.75 in 3D: between the top
  layer, <= 1.5 / 2.51 next to walls, and the second layer, 1.97 / 2.97, on a lattice at
  h = 1.3 dx; Lee et al. use 1.5 / 2.4).
- ``number_density``: the kernel sum sum_j V_j W_ij (Shepard denominator), 1 in a full support,
  ~0.5 at a flat surface (Koshizuka & Oka 1996, MPS). Marked when below ``threshold``
  (default 0.9).

Wall (dummy) particles count as neighbours, so walls never read as free surface. Only fluid
particles are marked.
"""

from __future__ import annotations

import torch

from .operators import Pairs, dot
from .state import FLUID

DEFAULT_THRESHOLD = {
    ("divergence", 2): 1.75,
    ("divergence", 3): 2.75,
    ("number_density", 2): 0.9,
    ("number_density", 3): 0.9,
}
METHODS = ("divergence", "number_density")


def position_divergence(V: torch.Tensor, pairs: Pairs) -> torch.Tensor:
    """div r_i = -sum_j V_j r_ij . gradW_ij (r_ij = x_i - x_j), (N,); d in a full support."""
    return -pairs.sum_i(V[pairs.j] * dot(pairs.x_ij, pairs.gradW_ij))


def number_density(V: torch.Tensor, pairs: Pairs, w0: float) -> torch.Tensor:
    """sum_j V_j W_ij including the self term V_i W(0), (N,); 1 in a full support."""
    return pairs.sum_i(V[pairs.j] * pairs.w_ij) + V * w0


def outward_normal(V: torch.Tensor, pairs: Pairs) -> torch.Tensor:
    """Unit outward normals n_i = -grad C_i / |grad C_i|, grad C_i = sum_j V_j gradW_ij (N, d)
    (the kernel-sum gradient points into the fluid; 0 for a particle with no neighbours)."""
    gC = pairs.sum_i(V[pairs.j][:, None] * pairs.gradW_ij)
    return -gC / torch.linalg.vector_norm(gC, dim=-1, keepdim=True).clamp(min=1e-30)


def detect(
    V: torch.Tensor,
    kind: torch.Tensor,
    pairs: Pairs,
    *,
    method: str = "divergence",
    threshold: float | None = None,
    w0: float | None = None,
) -> torch.Tensor:
    """Boolean (N,) mask of free-surface fluid particles.

    Args:
        V: (N,) particle volumes [m^d]. kind: (N,) particle kinds. pairs: pair geometry.
        method: 'divergence' | 'number_density'. threshold: None = the default per method
            and dimension (DEFAULT_THRESHOLD). w0: kernel value at r = 0 (number_density only).
    """
    d = pairs.x_ij.shape[-1]
    if method not in METHODS:
        raise ValueError(f"free-surface method = {method!r}: allowed {list(METHODS)}")
    thr = DEFAULT_THRESHOLD[(method, d)] if threshold is None else float(threshold)
    if method == "divergence":
        ind = position_divergence(V, pairs)
    else:
        if w0 is None:
            raise ValueError("number_density free-surface detection needs w0 = kernel W(0)")
        ind = number_density(V, pairs, w0)
    return (kind == FLUID) & (ind < thr)
