"""Time per step of VMS against ISPH and WCSPH on the same coarse dam break (2D Lobovsky
geometry), from rest, each scheme at its own adaptive step; also the VMS/ISPH front position
and kinetic energy at the end (they should agree: beta ~ 1 for water).

    .venv/bin/python benchmarks/vms_timing.py --dx 0.02 --t-end 0.1 [--schemes vms isph wcsph
        wcsph+compile vms+table vms+compile]

Also the ratios the performance issue asks for: time per step and mean time step of each
implicit scheme over WCSPH (eager, and ``wcsph+compile`` = the fused kernels) at the same
particle count. ``vms+table`` / ``vms+compile``: VMS with ``scheme.block_table=true`` /
``scheme.compile=true`` (its block operator on the padded table, eager / compiled).

Writes ``runs/bench/vms_timing.json`` (one record per scheme) and a bar plot of the time
per step and the wall time to t_end, ``runs/bench/vms_timing.png``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from torchsph.cli import compose
from torchsph.simulation import Simulation


def run(scheme, dx, t_end, extra=()):
    name = scheme
    if scheme.endswith("+compile"):
        scheme, extra = scheme.split("+")[0], (*extra, "scheme.compile=true")
    elif scheme == "vms+table":  # the block operator on the padded table, eager
        scheme, extra = "vms", (*extra, "scheme.block_table=true")
    ov = ["scene=dam_break", f"scheme={scheme}", f"scene.dx={dx}", *extra]
    if scheme == "vms":
        ov.append("solver=mg_fgmres")
    if scheme == "wcsph" and "scheme.compile=true" not in extra:
        ov.append("scheme.compile=false")  # eager unless asked (the default auto may fuse)
    sim = Simulation.from_config(compose(ov))
    s = sim.initial_state()
    s = sim(s, sim.stable_dt(s))  # warm-up step (neighbour build, first solve)
    if "scheme.compile=true" in extra:
        for _ in range(3):  # compile outside the timed window
            s = sim(s, sim.stable_dt(s))
    steps, t0, t_start = 0, time.perf_counter(), s.t
    its = []
    while s.t < t_end - 1e-12:
        s = sim(s, min(sim.stable_dt(s), t_end - s.t))
        steps += 1
        its.append(getattr(sim.scheme, "last_stats", {}).get("iterations", 0))
    sec = time.perf_counter() - t0
    f = s.kind == 0
    front = float(s.x[f & (s.x[:, 1] < 0.1), 0].max())
    ke = float(0.5 * (s.m[f] * (s.v[f] ** 2).sum(1)).sum())
    return dict(
        scheme=name,
        steps=steps,
        dt_mean=(s.t - t_start) / max(steps, 1),
        s_per_step=sec / max(steps, 1),
        seconds=sec,
        front=front,
        ke=ke,
        its_mean=sum(its) / max(len(its), 1),
        n=s.n,
    )


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dx", type=float, default=0.02)
    ap.add_argument("--t-end", type=float, default=0.1)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--schemes", nargs="+", default=["vms", "isph", "wcsph", "wcsph+compile"])
    ap.add_argument(
        "--implicit-set",
        nargs="*",
        default=[],
        help="overrides for the implicit schemes only (e.g. scheme.cfl=0.4)",
    )
    ap.add_argument("--out", default="vms_timing", help="file stem under runs/bench")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    print("scheme | particles | steps | mean dt [s] | s/step | wall s | front [m] | KE [J/m] | its")
    rows = []
    for scheme in a.schemes:
        extra = a.implicit_set if scheme.split("+")[0] in ("isph", "vms") else ()
        r = run(scheme, a.dx, a.t_end, extra)
        rows.append(r)
        print(
            f"{r['scheme']} | {r['n']} | {r['steps']} | {r['dt_mean']:.3g} | "
            f"{r['s_per_step']:.4f} | {r['seconds']:.1f} | "
            f"{r['front']:.4f} | {r['ke']:.3f} | {r['its_mean']:.1f}",
            flush=True,
        )
    by = {r["scheme"]: r for r in rows}
    for base in ("wcsph", "wcsph+compile"):
        for imp in ("isph", "vms", "vms+table", "vms+compile"):
            if base in by and imp in by:
                b, r = by[base], by[imp]
                print(
                    f"{imp} / {base}: step time x{r['s_per_step'] / b['s_per_step']:.2f}, "
                    f"time step x{r['dt_mean'] / b['dt_mean']:.1f}, "
                    f"wall time to t_end x{r['seconds'] / b['seconds']:.2f}"
                )
    out = Path(__file__).resolve().parents[1] / "runs" / "bench"
    out.mkdir(parents=True, exist_ok=True)
    meta = dict(dx=a.dx, t_end=a.t_end, threads=a.threads, implicit_set=a.implicit_set, runs=rows)
    (out / f"{a.out}.json").write_text(json.dumps(meta, indent=1))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(8, 3))
    names = [r["scheme"] for r in rows]
    ax[0].bar(names, [1e3 * r["s_per_step"] for r in rows])
    ax[0].set_ylabel("ms per step")
    ax[1].bar(names, [r["seconds"] for r in rows])
    ax[1].set_ylabel(f"wall s to t = {a.t_end} s")
    fig.suptitle(f"dam break dx = {a.dx} m, {a.threads} thread(s)")
    fig.tight_layout()
    fig.savefig(out / f"{a.out}.png", dpi=110)
    print(f"wrote {out / (a.out + '.json')} and {out / (a.out + '.png')}")


if __name__ == "__main__":
    main()
