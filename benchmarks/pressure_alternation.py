"""Does a run's wall pressure alternate from step to step? Statistics of the raw probe series.

Two modes, both printing one row per (run or variant, sensor): mean and standard deviation of
the raw (unfiltered) P* = p/(rho g H), its lag-1 and lag-2 autocorrelation (a pressure that
flips sign every step has lag-1 near -1 and lag-2 near +1) and the frequency of the largest
spectral peak (the step-to-step mode is at 1/(2 dt), 5 kHz at dt = 1e-4 s).

    # from the probe series of finished runs, over t* in [2.8, 3.7] (after the first impact)
    python benchmarks/pressure_alternation.py series runs/isph_0.005_cond10 runs/isph_report_anchor

    # N steps from a frame of a run, once per variant (probes every step)
    python benchmarks/pressure_alternation.py steps runs/isph_report_anchor --frame 11 \\
        --steps 120 --variant "midpoint:scheme=isph" \\
        --variant "euler:scheme=isph scheme.time_integration=euler" \\
        --set experiment=lobovsky_report scheme.dt=1e-4

Writes runs/bench/pressure_alternation_<mode>.json.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

SENSORS = ("S1", "S2", "S3")


def stats(P: np.ndarray, dt: float) -> dict:
    """Mean, sd, lag-1/lag-2 autocorrelation and spectral peak [Hz] of a series (n,)."""
    d = P - P.mean()
    dd = max(float(np.dot(d, d)), 1e-300)
    spec = np.abs(np.fft.rfft(d)) ** 2
    freq = np.fft.rfftfreq(len(d), d=dt)
    return {
        "mean": float(P.mean()),
        "sd": float(P.std()),
        "ac1": float(np.dot(d[:-1], d[1:]) / dd),
        "ac2": float(np.dot(d[:-2], d[2:]) / dd),
        "f_peak_hz": float(freq[1 + int(np.argmax(spec[1:]))]) if len(d) > 2 else math.nan,
    }


def from_series(run: str, lo: float, hi: float) -> dict:
    """Statistics of the run file's probe series over t* in [lo, hi]."""
    import yaml

    from torchsph.io.reader import RunFile

    with RunFile(run) as rf:
        sc = yaml.safe_load(rf.config)["scene"]
        pr = rf.series("probes")
    H, g, rho = float(sc["H"]), float(sc["g"]), float(sc["rho0"])
    t_star = pr["t"] / math.sqrt(H / g)
    w = (t_star >= lo) & (t_star <= hi)
    dt = float(np.median(np.diff(pr["t"][w])))
    return {s: stats(pr[s][w] / (rho * g * H), dt) for s in SENSORS}


class _ProbeSink:
    """The part of a run writer ``Simulation.run`` needs, keeping only the probe rows."""

    n_frames = 1
    times = [math.inf]
    derived_fields = ()

    def __init__(self) -> None:
        self.rows: list[dict] = []

    def write_frame(self, *args, **kwargs) -> None:
        pass

    def write_series(self, group: str, row: dict) -> None:
        if group == "probes":
            self.rows.append({k: float(v) for k, v in row.items()})


def from_steps(run: str, frame: int, steps: int, overrides: list[str]) -> dict:
    """Statistics of the probes over ``steps`` steps from ``frame`` of ``run``."""
    from step_agreement import state_from_frame

    from torchsph.cli import compose
    from torchsph.simulation import Simulation

    cfg = compose(["output.progress=false", "output.probe_every=0", *overrides])
    sim = Simulation.from_config(cfg)
    state = state_from_frame(sim, str(Path(run) / "dam_break.h5"), frame)
    sink = _ProbeSink()
    t0 = time.perf_counter()
    state, info = sim.run(state, n_steps=steps, writer=sink)
    sc = cfg["scene"]
    rho_g_H = float(sc["rho0"]) * float(sc["g"]) * float(sc["H"])
    t = np.array([r["t"] for r in sink.rows])
    dt = float(np.median(np.diff(t)))
    out = {s: stats(np.array([r[s] for r in sink.rows]) / rho_g_H, dt) for s in SENSORS}
    out["_run"] = {"t_end": float(state.t), "seconds": time.perf_counter() - t0}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("mode", choices=["series", "steps"])
    ap.add_argument("runs", nargs="+", help="run folders (steps: one)")
    ap.add_argument("--t-star", nargs=2, type=float, default=(2.8, 3.7), help="series window")
    ap.add_argument("--frame", type=int, default=11, help="steps: the frame to start from")
    ap.add_argument("--steps", type=int, default=120, help="steps: steps per variant")
    ap.add_argument("--variant", action="append", default=[], help="steps: NAME:OVERRIDES")
    ap.add_argument("--set", nargs="*", default=[], help="steps: overrides for every variant")
    a = ap.parse_args(argv)
    results = {}
    if a.mode == "series":
        for run in a.runs:
            results[run] = from_series(run, *a.t_star)
    else:
        sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
        import torch

        torch.set_num_threads(1)
        for v in a.variant or ["default:"]:
            name, _, over = v.partition(":")
            results[name] = from_steps(a.runs[0], a.frame, a.steps, [*a.set, *over.split()])
    out = Path("runs/bench")
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"pressure_alternation_{a.mode}.json"
    path.write_text(json.dumps(results, indent=2))
    print(
        f"{'run / variant':40s} {'sensor':>6} {'mean':>6} {'sd':>6} {'ac1':>6} {'ac2':>6} {'f_peak':>8}"
    )
    for name, per in results.items():
        for s in SENSORS:
            r = per[s]
            print(
                f"{name:40s} {s:>6} {r['mean']:6.2f} {r['sd']:6.2f} {r['ac1']:+6.2f} "
                f"{r['ac2']:+6.2f} {r['f_peak_hz']:7.0f}"
            )
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
