"""Skip what a scene does not need: WCSPH step time with physics switched off, in one process.

.venv/bin/python benchmarks/skip_physics.py
"""

import time

import torch

from torchsph.cli import compose
from torchsph.simulation import Simulation

torch.set_num_threads(1)


def t_step(over, n=15):
    sim = Simulation.from_config(
        compose(["scene=dam_break", "scene.dx=0.0042", "runtime.dtype=float32"] + over)
    )
    s = sim.initial_state()
    for _ in range(3):
        s = sim(s, 1e-4)
    t0 = time.perf_counter()
    for _ in range(n):
        s = sim(s, 1e-4)
    return (time.perf_counter() - t0) / n * 1e3, s.n, sim.neighbours.n_builds


res = {}
for _r in range(2):
    for name, over in (
        ("full", []),
        ("nu=0", ["scene.nu=0"]),
        ("skin=0", ["neighbours.skin=0"]),
        ("molteni", ["scheme.delta_form=molteni"]),
        ("delta=0", ["scheme.delta=0"]),
    ):
        ms, n, b = t_step(over)
        res.setdefault(name, []).append(ms)
for k, v in res.items():
    print(f"{k:8s} ms/step min {min(v):.1f}  runs {[round(x, 1) for x in v]}")
