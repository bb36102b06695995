"""WCSPH throughput on the 2D Lobovsky et al. (2014) dam break at three sizes and two dtypes.

For each case: build the scene at the spacing that gives about the asked particle count, take
``--warmup`` steps, then time ``--steps`` steps (neighbour rebuilds included, as in a run).
Writes runs/bench/throughput.json (a list of records with keys scheme, dim, n_particles, dtype,
device, steps, seconds, us_per_particle_step, neighbour_seconds, bytes_per_particle, plus
n_pairs, pairs_per_particle, neighbour_builds, threads, torch), a PNG plot, and prints a table.

    .venv/bin/python benchmarks/throughput.py [--sizes 1e4 4e4 1.6e5] [--dtypes float32 float64]
        [--steps 40] [--device cpu|cuda] [--threads 0]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(ROOT))

from torchsph.cli import compose  # noqa: E402
from torchsph.simulation import Simulation  # noqa: E402

OUT_DIR = ROOT / "runs" / "bench"
# fluid 0.6 m x 0.3 m plus three wall layers around a 1.61 m x 0.6 m tank (walls to 0.6 m)
FLUID_AREA, WALL_LENGTH = 0.6 * 0.3, 1.61 + 2 * 0.6


def spacing_for(n: float, layers: int = 3) -> float:
    """dx with about n particles: n = A/dx^2 + layers * Lw / dx (a quadratic in 1/dx)."""
    a, b = FLUID_AREA, layers * WALL_LENGTH
    inv = (-b + math.sqrt(b * b + 4 * a * n)) / (2 * a)
    return 1.0 / inv


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def held_bytes(*objs) -> int:
    """Bytes of the distinct tensor storages reachable from objs (state fields and extras,
    the neighbour list and its caches, stored pair geometry): what a step keeps alive."""
    seen, total = set(), 0

    def visit(o, depth=0):
        nonlocal total
        if depth > 4 or o is None:
            return
        if isinstance(o, torch.Tensor):
            if o.layout == torch.sparse_csr:
                for t in (o.crow_indices(), o.col_indices(), o.values()):
                    visit(t, depth + 1)
                return
            st = o.untyped_storage()
            if st.data_ptr() not in seen:
                seen.add(st.data_ptr())
                total += st.nbytes()
        elif isinstance(o, dict):
            for v in o.values():
                visit(v, depth + 1)
        elif isinstance(o, (list, tuple)):
            for v in o:
                visit(v, depth + 1)
        elif hasattr(o, "__dataclass_fields__"):
            for k in o.__dataclass_fields__:
                visit(getattr(o, k), depth + 1)

    for o in objs:
        visit(o)
    return total


def run_case(n: float, dtype: str, device: str, steps: int, warmup: int, compile=False) -> dict:
    dx = spacing_for(n)
    cfg = compose(
        [
            "scene=dam_break",
            f"scene.dx={dx:.6g}",
            f"runtime.dtype={dtype}",
            f"runtime.device={device}",
            f"scheme.compile={'true' if compile else 'false'}",
        ]
    )
    sim = Simulation.from_config(cfg)
    state = sim.initial_state()
    for _ in range(warmup):
        state = sim(state, sim.stable_dt(state))
    dev = state.device
    sync(dev)
    nb = sim.neighbours
    b0, s0 = nb.n_builds, nb.build_seconds
    t0 = time.perf_counter()
    for _ in range(steps):
        state = sim(state, sim.stable_dt(state))
    sync(dev)
    seconds = time.perf_counter() - t0
    builds = nb.n_builds - b0
    build_s = nb.build_seconds - s0
    # what the step keeps alive, before the timed build below adds a pair geometry
    held = held_bytes(state, nb.nl, nb._last) / state.n
    if builds == 0:  # no rebuild in the timed window: time one on purpose, and count it
        t1 = time.perf_counter()
        state, _ = nb.update(state, force=True, geometry=not compile)
        sync(dev)
        build_s = time.perf_counter() - t1
    nl = nb.nl
    return {
        "scheme": "wcsph",
        "compiled": bool(compile),
        "dim": state.dim,
        "n_particles": state.n,
        "dx": dx,
        "dtype": dtype,
        "device": str(dev) if dev.type == "cpu" else torch.cuda.get_device_name(dev),
        "steps": steps,
        "seconds": seconds,
        "us_per_particle_step": seconds / steps / state.n * 1e6,
        "neighbour_seconds": build_s,
        "neighbour_builds": builds,
        "neighbour_us_per_particle_build": build_s / max(builds, 1) / state.n * 1e6,
        "n_pairs": nl.n_pairs,
        "pairs_per_particle": nl.n_pairs / state.n,
        "bytes_per_particle": nl.nbytes() / state.n,
        # state + list + its caches + the stored pair geometry, after the timed steps
        "held_bytes_per_particle": held,
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
    }


def plot(records, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    for dt, comp in sorted({(r["dtype"], r.get("compiled", False)) for r in records}):
        rs = sorted(
            (r for r in records if r["dtype"] == dt and r.get("compiled", False) == comp),
            key=lambda r: r["n_particles"],
        )
        label = dt + (" compiled" if comp else "")
        ax.plot(
            [r["n_particles"] for r in rs],
            [r["us_per_particle_step"] for r in rs],
            "o-",
            label=label,
        )
    ax.set_xscale("log")
    ax.set_xlabel("particles")
    ax.set_ylabel("us per particle-step")
    ax.set_title(f"WCSPH 2D dam break, {records[0]['device']}")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--sizes", type=float, nargs="+", default=[1e4, 4e4, 1.6e5])
    ap.add_argument("--dtypes", nargs="+", default=["float32", "float64"])
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = default)")
    ap.add_argument("--out", type=Path, default=OUT_DIR / "throughput.json")
    ap.add_argument(
        "--compile", action="store_true", help="also time scheme.compile=true (inductor)"
    )
    a = ap.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    records = []
    print(
        f"{'particles':>10} {'dtype':>8} {'steps':>5} {'s':>7} {'us/p-step':>9} "
        f"{'nbr s':>6} {'builds':>6} {'pairs/p':>7} {'list B/p':>8} {'held B/p':>8}"
    )
    for n in a.sizes:
        for dt, comp in [
            (d, c) for d in a.dtypes for c in ([False, True] if a.compile else [False])
        ]:
            r = run_case(n, dt, a.device, a.steps, a.warmup, compile=comp)
            records.append(r)
            print(
                f"{r['n_particles']:>10d} {dt + ('+c' if comp else ''):>8} {r['steps']:>5d} {r['seconds']:>7.2f} "
                f"{r['us_per_particle_step']:>9.2f} {r['neighbour_seconds']:>6.2f} "
                f"{r['neighbour_builds']:>6d} {r['pairs_per_particle']:>7.1f} "
                f"{r['bytes_per_particle']:>8.0f} {r['held_bytes_per_particle']:>8.0f}",
                flush=True,
            )
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(records, indent=2))
    png = a.out.with_suffix(".png")
    plot(records, png)
    print(f"wrote {a.out} and {png}")


if __name__ == "__main__":
    main()
