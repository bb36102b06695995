"""The size check before anything is allocated: a run whose particles cannot fit the device's
memory is refused (``ConfigError``, exit 2) saying N, the estimate and what is available.

Memory per particle [bytes], float64, 2D: the peak resident set of three steps of the 2D dam
break at two sizes (dx = 0.004 and 0.002, N = 13374 and 49233, CPU, one thread), differenced,
so the interpreter and library overhead cancels: the state, the neighbour list, the scheme's
working set (and for the implicit schemes the matrix and the solver). Measured: wcsph 453.7 ->
831.2 MB (10.5 kB per particle), isph 469.9 -> 659.9 MB (5.3 kB), vms 494.0 -> 969.7 MB (13.3 kB). 3D runs have about 3x the
neighbours per particle: x 3. float32 halves the floating-point part: x 0.6 (the int64
neighbour indices stay). The check refuses only runs over ``SAFETY`` x the available memory:
the estimate is a guide, not a bound.
"""

from __future__ import annotations

import math

import torch

from ..errors import ConfigError
from ..scenes.estimate import estimate_count

#: measured peak bytes per particle, float64, 2D (see the module docstring)
BYTES_PER_PARTICLE = {"wcsph": 10_500, "isph": 5_300, "vms": 13_300}
DIM_FACTOR = {1: 0.5, 2: 1.0, 3: 3.0}
DTYPE_FACTOR = {"float64": 1.0, "float32": 0.6}
SAFETY = 1.0  # refuse estimates above SAFETY x available


def available_bytes(device: torch.device) -> int | None:
    """Free memory [bytes] of ``device``: CUDA ``mem_get_info``; CPU ``MemAvailable`` of
    /proc/meminfo (None where unknown: no check)."""
    if device.type == "cuda":
        try:
            return int(torch.cuda.mem_get_info(device)[0])
        except (RuntimeError, AssertionError):
            return None
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def bytes_needed(n: float, *, scheme: str, dim: int, dtype: str) -> float:
    """Estimated peak memory [bytes] of a run of ``n`` particles."""
    per = BYTES_PER_PARTICLE.get(scheme, max(BYTES_PER_PARTICLE.values()))
    return n * per * DIM_FACTOR.get(dim, 3.0) * DTYPE_FACTOR.get(dtype, 1.0)


def check_fits(c: dict, support: float) -> None:
    """Refuse (ConfigError) a validated config ``c`` whose estimated memory exceeds the free
    memory of its device; nothing is allocated. ``support``: the kernel support [m]."""
    sc = dict(c["scene"])
    name, dx = sc.pop("name"), float(sc.pop("dx"))
    n = estimate_count(name, dx=dx, support=support, **sc)
    if n is None:  # small: its coarse builds never grew large
        return
    device = torch.device(c["runtime"]["device"])
    free = available_bytes(device)
    need = bytes_needed(
        n, scheme=c["scheme"]["name"], dim=int(sc.get("dim", 2)), dtype=c["runtime"]["dtype"]
    )
    if free is None or need <= SAFETY * free:
        return
    raise ConfigError(
        f"scene.dx = {dx:g}: scene {name} would hold about N = {n:.3g} particles, needing "
        f"about {_gb(need)} for scheme {c['scheme']['name']} ({_gb(need / n * 1e6)} per "
        f"million particles), but {device.type} has {_gb(free)} available; use a coarser "
        f"scene.dx (about {dx * math.pow(need / free, 1 / int(sc.get('dim', 2))):.3g} fits)"
    )


def _gb(n: float) -> str:
    return f"{n / 1e9:.3g} GB"
