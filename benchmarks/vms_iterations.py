"""FGMRES iterations per step of the VMS block system vs resolution, viscosity and the
block preconditioner (multigrid or Jacobi on the velocity and Schur blocks).

Cases: start-up Poiseuille (walls, no free surface) at nu dt / dx^2 = 10 and 1000 for
dx = 1e-4, 5e-5, 2.5e-5 (10, 20, 40 particles across), ``--steps`` steps each from rest, and
a coarse dam break (free surface, beta ~ 1) for its first steps. Prints a table and writes
``runs/benchmarks/vms_iterations.csv``.

    .venv/bin/python benchmarks/vms_iterations.py            # all
    .venv/bin/python benchmarks/vms_iterations.py --quick    # two resolutions, MG blocks only
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import torch

from torchsph.cli import compose
from torchsph.simulation import Simulation

VARIANTS = {
    "MG/MG": ["solver.preconditioner=multigrid", "scheme.velocity_block=multigrid"],
    "Jac/MG": ["solver.preconditioner=multigrid", "scheme.velocity_block=jacobi"],
    "MG/Jac": ["solver.preconditioner=jacobi", "scheme.velocity_block=multigrid"],
    "Jac/Jac": ["solver.preconditioner=jacobi", "scheme.velocity_block=jacobi"],
}


def run_case(overrides, steps, dt=None):
    sim = Simulation.from_config(
        compose(["scheme=vms", "solver=mg_fgmres", "solver.maxiter=500", *overrides])
    )
    s = sim.initial_state()
    its, secs = [], []
    for _ in range(steps):
        step = sim.stable_dt(s) if dt is None else dt
        t0 = time.perf_counter()
        s = sim(s, step)
        secs.append(time.perf_counter() - t0)
        its.append(sim.scheme.last_stats["iterations"])
    n_fluid = int((s.kind == 0).sum())
    return its, secs, n_fluid, sim.scheme.last_stats["beta"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default="runs/benchmarks/vms_iterations.csv")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    dxs = [1e-4, 5e-5] if a.quick else [1e-4, 5e-5, 2.5e-5]
    variants = {"MG/MG": VARIANTS["MG/MG"]} if a.quick else VARIANTS
    rows = []
    print("case | visc | dx | fluid | beta | velocity/Schur | its max | its mean | s/step")
    for visc in (10.0, 1000.0):
        for dx in dxs:
            for name, ov in variants.items():
                dt = visc * dx * dx / 1e-6
                its, secs, nf, beta = run_case(
                    ["scene=poiseuille", f"scene.dx={dx}", *ov], a.steps, dt
                )
                row = dict(
                    case="poiseuille",
                    visc=visc,
                    dx=dx,
                    fluid=nf,
                    beta=beta,
                    blocks=name,
                    its_max=max(its),
                    its_mean=sum(its) / len(its),
                    s_per_step=sum(secs[1:]) / max(len(secs) - 1, 1),
                )
                rows.append(row)
                print(
                    f"poiseuille | {visc:g} | {dx:g} | {nf} | {beta:.3g} | {name} | {max(its)} | "
                    f"{row['its_mean']:.1f} | {row['s_per_step']:.3f}",
                    flush=True,
                )
    for dx in [0.02] if a.quick else [0.02, 0.01]:
        for name, ov in variants.items():
            its, secs, nf, beta = run_case(["scene=dam_break", f"scene.dx={dx}", *ov], 3 * a.steps)
            row = dict(
                case="dam_break",
                visc=0.0,
                dx=dx,
                fluid=nf,
                beta=beta,
                blocks=name,
                its_max=max(its),
                its_mean=sum(its) / len(its),
                s_per_step=sum(secs[1:]) / max(len(secs) - 1, 1),
            )
            rows.append(row)
            print(
                f"dam_break | - | {dx:g} | {nf} | {beta:.6f} | {name} | {max(its)} | "
                f"{row['its_mean']:.1f} | {row['s_per_step']:.3f}",
                flush=True,
            )
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
