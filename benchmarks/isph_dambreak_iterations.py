"""Pressure-solve iterations over a dam-break run: multigrid-PCG vs Jacobi-PCG (ISPH).

Runs the 2D Lobovsky dam break with ``scheme=isph`` once per solver group (``solver=mgcg``
and ``solver=jacobi_cg``), records per step ``t, preconditioner, iterations, seconds`` (plus
residual, converged, unknowns) to ``runs/bench/isph_dambreak_iterations.json`` and prints the
median iterations and solve seconds before and after the impact on the downstream wall
(t* = t sqrt(g/H) = 2.44, NUMERICS §7: S1 rises at t* = 2.444).

    .venv/bin/python benchmarks/isph_dambreak_iterations.py --dx 0.01 --t-end 1.0
    .venv/bin/python benchmarks/isph_dambreak_iterations.py --solvers mgcg --start both  # warm
                                                              # start against p = 0

A run that fails (SimulationError, non-finite fields) keeps the records up to the failure and
says so in the JSON (``failed``).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def run_one(solver: str, dx: float, t_end: float, extra: list[str], cold: bool = False) -> dict:
    """One run; ``cold``: every pressure solve starts from p = 0 instead of the previous
    step's pressure (the scheme's warm start reads ``state.p`` only)."""
    from torchsph.cli import compose
    from torchsph.simulation import Simulation

    sim = Simulation.from_config(
        compose(
            ["scene=dam_break", "scheme=isph", f"solver={solver}", f"scene.dx={dx}"]
            + ["neighbours.skin=0.3"]
            + extra
        )
    )
    state = sim.initial_state()
    recs, failed = [], None
    t0 = time.perf_counter()
    try:
        while state.t < t_end - 1e-12:
            if cold:
                state = state.replace(p=torch.zeros_like(state.p))
            state = sim(state, min(sim.stable_dt(state), t_end - state.t))
            st = sim.scheme.last_stats
            recs.append(
                {
                    "t": state.t,
                    "preconditioner": st["preconditioner"],
                    "iterations": st["iterations"],
                    "seconds": st["seconds"] + st["setup_seconds"],
                    "solve_seconds": st["seconds"],
                    "setup_seconds": st["setup_seconds"],
                    "residual": st["residual"],
                    "converged": st["converged"],
                    "fallback": st["fallback"],
                    "unknowns": st["unknowns"],
                }
            )
            if len(recs) % 20 == 0:
                sim.check(state, len(recs))
    except Exception as exc:  # keep what we have
        failed = f"{type(exc).__name__}: {exc}"[:500]
    return {
        "solver": solver + (" cold" if cold else ""),
        "records": recs,
        "failed": failed,
        "wall_seconds": time.perf_counter() - t0,
        "t_reached": state.t,
        "H": sim.scene.info["H"],
    }


def medians(recs, t_imp):
    out = {}
    for name, sel in (("before", lambda r: r["t"] < t_imp), ("after", lambda r: r["t"] >= t_imp)):
        rs = [r for r in recs if sel(r)]
        out[name] = {
            "steps": len(rs),
            "median_iterations": statistics.median([r["iterations"] for r in rs]) if rs else None,
            "median_seconds": statistics.median([r["seconds"] for r in rs]) if rs else None,
            "all_converged": all(r["converged"] for r in rs),
        }
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dx", type=float, default=0.01)
    ap.add_argument("--t-end", type=float, default=1.0)
    ap.add_argument("--solvers", nargs="+", default=["mgcg", "jacobi_cg"])
    ap.add_argument(
        "--start",
        choices=["warm", "cold", "both"],
        default="warm",
        help="initial guess of each solve: the previous pressure (warm, the scheme's) or 0",
    )
    ap.add_argument("--out", default=str(ROOT / "runs" / "bench" / "isph_dambreak_iterations.json"))
    ap.add_argument("overrides", nargs="*", help="extra Hydra overrides, e.g. scheme.cfl=0.1")
    a = ap.parse_args(argv)
    colds = {"warm": [False], "cold": [True], "both": [False, True]}[a.start]
    results = [run_one(s, a.dx, a.t_end, a.overrides, c) for s in a.solvers for c in colds]
    H = results[0]["H"]
    t_imp = 2.44 * math.sqrt(H / 9.81)
    summary = {r["solver"]: medians(r["records"], t_imp) for r in results}
    records = [
        {k: rec[k] for k in ("t", "preconditioner", "iterations", "seconds")}
        | {"solver": r["solver"], "residual": rec["residual"], "converged": rec["converged"]}
        for r in results
        for rec in r["records"]
    ]
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "dx": a.dx,
                "t_end": a.t_end,
                "t_impact": t_imp,
                "overrides": a.overrides,
                "summary": summary,
                "runs": [
                    {k: r[k] for k in ("solver", "failed", "wall_seconds", "t_reached")}
                    for r in results
                ],
                "records": records,
            },
            indent=1,
        )
    )
    print(f"dam break dx = {a.dx} m, impact at t = {t_imp:.3f} s (t* = 2.44); {out}")
    print(f"{'solver':<16}{'phase':<8}{'steps':>7}{'median its':>12}{'median s':>12}{'conv':>6}")
    for r in results:
        for ph in ("before", "after"):
            m = summary[r["solver"]][ph]
            mi = "-" if m["median_iterations"] is None else f"{m['median_iterations']:.0f}"
            ms = "-" if m["median_seconds"] is None else f"{m['median_seconds']:.4f}"
            print(
                f"{r['solver']:<16}{ph:<8}{m['steps']:>7}{mi:>12}{ms:>12}{str(m['all_converged']):>6}"
            )
        if r["failed"]:
            print(f"  {r['solver']} stopped at t = {r['t_reached']:.4f} s: {r['failed'][:200]}")


if __name__ == "__main__":
    main()
