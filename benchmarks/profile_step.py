"""Phase table of one explicit WCSPH step (cProfile, cumulative seconds per phase).

    .venv/bin/python benchmarks/profile_step.py [--dx 0.00106] [--dtype float32] [--steps 10]
        [--threads 1] [--compile]

Phases: neighbour build, pair geometry, density rate (continuity + delta-SPH incl. the
correction matrix), momentum (walls, pressure gradient, viscosity), the rest of the step.
Default dx gives about 1.6e5 particles on the 2D Lobovsky dam break.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from torchsph.cli import compose  # noqa: E402
from torchsph.simulation import Simulation  # noqa: E402

PHASES = {
    "neighbour build": ("neighbours.py", "build"),
    "pair geometry": ("operators.py", "pair_geometry"),
    "density rate (continuity + delta-SPH)": ("wcsph.py", "density_rate"),
    "  of which correction matrix": ("operators.py", "correction_matrix"),
    "momentum (walls, pressure, viscosity)": ("wcsph.py", "acceleration"),
    "  of which wall extrapolation": ("boundary.py", "extrapolate_wall"),
    "  of which viscous term": ("operators.py", "viscous_morris"),
    "stable dt": ("wcsph.py", "stable_dt"),
}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dx", type=float, default=0.00106)
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--compile", action="store_true")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    over = ["scene=dam_break", f"scene.dx={a.dx}", f"runtime.dtype={a.dtype}"]
    if a.compile:
        over.append("scheme.compile=true")
    sim = Simulation.from_config(compose(over))
    s = sim.initial_state()
    for _ in range(3):
        s = sim(s, sim.stable_dt(s))
    sim.neighbours.update(s, force=True)  # one build inside the profiled window
    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.enable()
    s, _ = sim.neighbours.update(s, force=True)
    for _ in range(a.steps):
        s = sim(s, sim.stable_dt(s))
    prof.disable()
    total = time.perf_counter() - t0
    st = pstats.Stats(prof)
    cum = {}
    for (fname, _line, func), (_cc, _nc, _tt, ct, _callers) in st.stats.items():
        for phase, (f, fn) in PHASES.items():
            if fname.endswith(f) and func == fn:
                cum[phase] = cum.get(phase, 0.0) + ct
    n = s.n
    print(
        f"{n} particles, {a.dtype}, {a.threads} thread(s), {a.steps} steps + 1 build, "
        f"torch {torch.__version__}{', compiled' if a.compile else ''}"
    )
    print(f"{'phase':42s} {'s total':>8s} {'us/particle/step':>17s} {'share':>6s}")
    for phase in PHASES:
        v = cum.get(phase, 0.0)
        per = v / n * 1e6 / (1 if phase == "neighbour build" else a.steps)
        print(f"{phase:42s} {v:8.3f} {per:17.3f} {v / total:6.1%}")
    print(f"{'all (wall)':42s} {total:8.3f} {total / a.steps / n * 1e6:17.3f}")


if __name__ == "__main__":
    main()
