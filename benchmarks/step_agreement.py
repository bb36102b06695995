"""Do two schemes take the same step? One step, then N steps, of each from the same run frame.

From a frame of a run's HDF5 file (positions, velocities, pressures, densities), builds the
state in each scheme's simulation, takes one step of each and reports max |dv|, max |dp| over
the fluid against the first scheme; then steps each scheme N times on its own and reports the
fastest fluid speed, the 1 % pressure quantile and the front position along the way. Used to
tell a different per-step map from a sensitive trajectory (docs/validation.md, VMS section).

    python benchmarks/step_agreement.py runs/vms_0.01_mg --frame 2 --steps 1000 \\
        --schemes "isph:scheme=isph" "vms:scheme=vms scheme.time_integration=midpoint" \\
        --set scene=dam_break scene.dx=0.01 scheme.dt=1e-4 neighbours.skin=0.3

Writes runs/bench/step_agreement.json and .png; prints a short table.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import torch

from torchsph.cli import compose
from torchsph.io.reader import RunFile
from torchsph.simulation import Simulation


def state_from_frame(sim: Simulation, h5: str, frame: int):
    """The simulation's initial state with x, v, p, rho of ``frame`` (matched by particle id)
    of the run ``h5`` (a run file, its folder or its .xdmf)."""
    with RunFile(h5) as rf:
        fr = rf.frame(frame)
    data = {k: torch.as_tensor(fr[k]) for k in ("id", "x", "v", "p", "rho")}
    t = fr["t"]
    s0 = sim.initial_state()
    ids = data["id"].long()
    rows = torch.argsort(s0.id)[ids]
    if not torch.equal(s0.id[rows], ids):
        raise ValueError(f"{h5}: frame {frame} ids do not match the scene's particles")
    st = s0.replace(
        x=data["x"].to(s0.dtype),
        v=data["v"].to(s0.dtype),
        p=data["p"].to(s0.dtype),
        rho=data["rho"].to(s0.dtype),
        m=s0.m[rows],
        kind=s0.kind[rows],
        id=ids,
        t=t,
    )
    per = {k: v[rows] for k, v in s0.extra.items() if torch.is_tensor(v) and v.shape[:1] == (s0.n,)}
    return sim.scheme.initialise(st.with_extra(**per))


def by_id(s):
    o = torch.argsort(s.id)
    return s.x[o], s.v[o], s.p[o], s.kind[o]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", help="run folder with dam_break.h5 (or another scene's .h5)")
    ap.add_argument("--frame", type=int, default=2, help="frame index in the file")
    ap.add_argument("--steps", type=int, default=1000, help="steps of each scheme on its own")
    ap.add_argument("--dt", type=float, default=1e-4, help="time step [s]")
    ap.add_argument(
        "--schemes",
        nargs="+",
        default=["isph:scheme=isph", "vms:scheme=vms scheme.time_integration=midpoint"],
        help="label:overrides (space separated) per scheme; the first is the reference",
    )
    ap.add_argument("--set", nargs="*", default=[], help="overrides common to all schemes")
    ap.add_argument("--out", default="runs/bench/step_agreement", help="output stem")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    h5 = a.run  # the run folder: RunFile finds its run file (or per-rank set)
    sims = {}
    for spec in a.schemes:
        label, _, ov = spec.partition(":")
        sims[label] = Simulation.from_config(compose([*a.set, *ov.split()]))
    # one step from the same state
    one = {}
    for label, sim in sims.items():
        one[label] = by_id(sim(state_from_frame(sim, h5, a.frame), a.dt))
    ref = next(iter(one))
    x0, v0, p0, k0 = one[ref]
    fl = k0 == 0
    result = {"run": a.run, "frame": a.frame, "dt": a.dt, "one_step": {}, "trajectory": {}}
    for label, (x, v, p, _k) in one.items():
        if label == ref:
            continue
        result["one_step"][label] = {
            "max_dv": float((v - v0)[fl].norm(dim=1).max()),
            "max_dp": float((p - p0)[fl].abs().max()),
            "max_dx": float((x - x0)[fl].norm(dim=1).max()),
        }
    # N steps each on its own
    every = max(1, a.steps // 20)
    for label, sim in sims.items():
        st = state_from_frame(sim, h5, a.frame)
        rec, t0 = [], time.perf_counter()
        for n in range(a.steps):
            st = sim(st, a.dt)
            if (n + 1) % every == 0:
                f = st.kind == 0
                rec.append(
                    {
                        "t": float(st.t),
                        "v_max": float(st.v[f].norm(dim=1).max()),
                        "p_1pct": float(np.percentile(st.p[f].numpy(), 1)),
                        "front": float(st.x[f, 0].max()),
                    }
                )
        result["trajectory"][label] = {"seconds": time.perf_counter() - t0, "samples": rec}
    os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
    with open(a.out + ".json", "w") as fh:
        json.dump(result, fh, indent=1)
    print(f"one step from frame {a.frame} of {h5}, against {ref}:")
    for label, d in result["one_step"].items():
        print(f"  {label:>10}: max|dv| {d['max_dv']:.2e} m/s  max|dp| {d['max_dp']:.2e} Pa")
    print(f"{a.steps} steps each:   t     v_max [m/s]   p 1% [Pa]   front x [m]")
    for label, tr in result["trajectory"].items():
        for r in tr["samples"][3::4]:
            print(
                f"  {label:>10} {r['t']:.4f} {r['v_max']:8.2f} {r['p_1pct']:10.0f} {r['front']:10.3f}"
            )
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(1, 2, figsize=(9, 3.5))
        for label, tr in result["trajectory"].items():
            t = [r["t"] for r in tr["samples"]]
            ax[0].plot(t, [r["v_max"] for r in tr["samples"]], label=label)
            ax[1].plot(t, [r["p_1pct"] for r in tr["samples"]], label=label)
        ax[0].set(xlabel="t [s]", ylabel="max fluid speed [m/s]")
        ax[1].set(xlabel="t [s]", ylabel="1 % pressure quantile [Pa]")
        ax[0].legend()
        fig.tight_layout()
        fig.savefig(a.out + ".png", dpi=110)
    except ImportError:
        pass
    print(f"wrote {a.out}.json")


if __name__ == "__main__":
    main()
