"""Several walls in one support: Poiseuille flow in a gap of n = 3, 6, 12 particle spacings
(every fluid particle sees both walls). Steady velocity error against the parabola
u = F y (gap - y) / (2 nu) and the pressure spread, for VMS and ISPH (implicit and explicit
viscosity) on the same particles.

    .venv/bin/python benchmarks/vms_narrow_channel.py

Writes ``runs/bench/vms_narrow_channel.json``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from torchsph.cli import compose
from torchsph.simulation import Simulation

GAP = 7.5e-4


def run(scheme, n, dt, t_end, extra=()):
    ov = ["scene=narrow_channel", f"scheme={scheme}", f"scene.n_across={n}"]
    ov += [f"scene.dx={GAP / n}", f"scheme.dt={dt}", *extra]
    if scheme == "vms":
        ov.append("solver=mg_fgmres")
    sim = Simulation.from_config(compose(ov))
    s = sim.initial_state()
    while s.t < t_end - 1e-12:
        s = sim(s, min(dt, t_end - s.t))
    f = s.kind == 0
    um = sim.scene.info["u_max"]
    err = float((s.v[f, 0] - sim.scene.analytic["v"](s.x)[f, 0]).abs().max() / um)
    dp = float(s.p[f].max() - s.p[f].min()) / (1000 * 2e-4 * GAP)
    return err, dp


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--explicit", action="store_true", help="also ISPH explicit viscosity (slow)")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    print("n across | VMS err | VMS dp/(rho F gap) | ISPH(implicit visc) err | ISPH(explicit) err")
    rows = []
    for n in (3, 6, 12):
        ev, dpv = run("vms", n, 0.5, 10.0)
        ei, _ = run("isph", n, 0.5, 10.0, ["scheme.viscosity=implicit"])
        ee = "-"
        if a.explicit or n == 3:
            h = 1.3 * GAP / n
            ee, _ = run("isph", n, 0.1 * h * h / 1e-6, 5.0, ["scheme.viscosity=explicit"])
            ee = f"{ee:.4f}"
        print(f"{n} | {ev:.4f} | {dpv:.1e} | {ei:.4f} | {ee}", flush=True)
        rows.append(dict(n_across=n, vms_error=ev, vms_dp=dpv, isph_implicit_error=ei))
        rows[-1]["isph_explicit_error"] = None if ee == "-" else float(ee)
    out = Path(__file__).resolve().parents[1] / "runs" / "bench" / "vms_narrow_channel.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rows, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
