"""Free surface of the incompressible schemes: detection, outward normal, the Dirichlet value
and the air-ghost flux of a truncated support.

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
particles are marked. The marked particles are Dirichlet rows with the pressure delta below the
surface, p_s = delta |grad p*| ramp(cos) (:func:`surface_pressure`) or the hydrostatic
p_s = rho0 delta max(0, -g . n) (:func:`hydrostatic_surface_pressure`); the air part of a
truncated support is filled with ghosts p_g = p_i + grad p* . (x_g - x_i)
(:func:`air_ghost_flux`).
"""

from __future__ import annotations

import torch

from ..pairs import Pairs, dot
from ..state import FLUID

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


def kernel_sum_gradient(V: torch.Tensor, pairs: Pairs) -> torch.Tensor:
    """grad C_i = sum_j V_j gradW_ij (N, d) [1/m]: 0 in a full support, pointing into the fluid
    at a free surface."""
    return pairs.sum_i(V[pairs.j][:, None] * pairs.gradW_ij)


def outward_normal(V: torch.Tensor, pairs: Pairs) -> torch.Tensor:
    """Unit outward normals n_i = -grad C_i / |grad C_i|, grad C_i = sum_j V_j gradW_ij (N, d)
    (the kernel-sum gradient points into the fluid; 0 for a particle with no neighbours)."""
    gC = kernel_sum_gradient(V, pairs)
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


def surface_pressure(
    grad_p: torch.Tensor, normal: torch.Tensor, delta, eps: float = 1e-30
) -> torch.Tensor:
    """Dirichlet value p_s = delta |grad p*| clamp(2 cos, 0, 1) >= 0 (N,) [Pa]: the pressure
    delta [m] (a number or (N,)) below a surface where p = 0, grad p* (N, d) [Pa/m] the
    pressure-gradient estimate, ramped to 0 where grad p* is not inward (cos < 0.5 to the
    inward normal -n; n (N, d) the outward unit normal)."""
    gmag = torch.linalg.vector_norm(grad_p, dim=-1)
    cos = -dot(normal, grad_p) / gmag.clamp(min=eps)
    return (delta * gmag * (2.0 * cos).clamp(0.0, 1.0)).clamp(min=0.0)


def hydrostatic_surface_pressure(normal: torch.Tensor, gravity: torch.Tensor, rho0_delta):
    """p_s = rho0 delta max(0, -g . n) (N,) [Pa]: the hydrostatic pressure delta below the
    surface; ``rho0_delta`` = rho0 delta [kg/m^2], gravity (d,) [m/s^2], normal (N, d)."""
    return (rho0_delta * (-(normal @ gravity))).clamp(min=0.0)


def laplacian_moment(a: torch.Tensor, present: torch.Tensor, pairs: Pairs) -> torch.Tensor:
    """m_i = sum_{j present} a_ij x_ij (N, d): the first moment of the Laplacian weights a (P,)
    over the particles that take part in the matrix (a full lattice support sums to 0, so
    -m_i is the moment of the missing part)."""
    aP = torch.where(present[pairs.j], a, torch.zeros_like(a))
    return pairs.sum_i(aP[:, None] * pairs.x_ij)


def air_ghost_flux(grad_p: torch.Tensor, moment: torch.Tensor) -> torch.Tensor:
    """The missing part of a truncated support filled with ghosts p_g = p_i + grad p* .
    (x_g - x_i): sum_missing a_ig (p_i - p_g) = -grad p* . sum_missing a_ig x_ig
    = grad p* . m_i (N,), m_i the moment of the present weights (:func:`laplacian_moment`;
    for the Morris weights, m_i ~ -2 grad C_i, :func:`kernel_sum_gradient`)."""
    return dot(grad_p, moment)
