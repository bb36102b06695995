"""Render speed of ``torchsph plot`` (viz.plot_frame) on synthetic run files.

Builds a 2D dam-break-like run file (fluid block plus three layers of wall
particles, one frame) with about 1e5 and 1e6 particles, times plot_frame end to
end (read the frame, rasterise, write the PNG) for the default numpy raster
method and, for comparison, ``ax.scatter(rasterized=True)``, prints a table
and writes runs/bench/render_speed.json.

    .venv/bin/python benchmarks/render_speed.py [--sizes 100000 1000000] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(ROOT))

from torchsph import viz  # noqa: E402
from torchsph.io.writer import RunWriter  # noqa: E402

OUT_DIR = ROOT / "runs" / "bench"


def write_run(path: Path, n_particles: int, seed: int = 0) -> int:
    """Dam-break-like 2D frame with about n_particles particles; returns the exact count."""
    rng = np.random.default_rng(seed)
    L, H, W, D = 4.0, 2.0, 2.0, 1.0  # tank length/height, water column width/depth [m]
    # fluid: W x D block at spacing dx; walls: 3 layers around the L x H tank
    # n ~ (W*D)/dx^2 + 3*(L + 2H)/dx  -> solve the quadratic for dx
    a, b = W * D, 3.0 * (L + 2.0 * H)
    inv = (-b + np.sqrt(b * b + 4.0 * a * n_particles)) / (2.0 * a)
    dx = 1.0 / inv
    xs = (np.arange(int(W / dx)) + 0.5) * dx
    ys = (np.arange(int(D / dx)) + 0.5) * dx
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    fluid = np.stack([X.ravel(), Y.ravel()], axis=-1)
    fluid += rng.normal(0.0, 0.05 * dx, fluid.shape)  # a little disorder, like a real run
    layers = []
    bx = (np.arange(-3, int(L / dx) + 3) + 0.5) * dx
    by = (np.arange(0, int(H / dx)) + 0.5) * dx
    for k in range(3):
        off = (k + 0.5) * dx
        layers.append(np.stack([bx, np.full_like(bx, -off)], axis=-1))
        layers.append(np.stack([np.full_like(by, -off), by], axis=-1))
        layers.append(np.stack([np.full_like(by, L + off), by], axis=-1))
    wall = np.concatenate(layers)
    x = np.concatenate([fluid, wall])
    n = x.shape[0]
    kind = np.r_[np.zeros(len(fluid), np.int8), np.ones(len(wall), np.int8)]
    v = np.zeros_like(x)
    fl = kind == 0
    v[fl, 0] = np.sqrt(2 * 9.81 * (D - x[fl, 1]).clip(0)) * x[fl, 0] / W
    v[fl, 1] = -0.3 * x[fl, 0] / W
    p = np.where(fl, 1000.0 * 9.81 * (D - x[:, 1]), 0.0)
    state = SimpleNamespace(
        **{k: torch.as_tensor(a) for k, a in dict(x=x, v=v, p=p, kind=kind).items()},
        rho=torch.as_tensor(1000.0 + p / 1e4),
        id=torch.arange(n),
        t=0.5,
    )
    meta = {"scene": "bench_dam_break", "dim": 2}
    w = RunWriter(path, config_yaml="", metadata=meta, fsync=False)
    w.write_frame(state)
    w.close(xdmf=False)  # one consolidated file, nothing beside it
    return n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000])
    ap.add_argument("--repeat", type=int, default=3, help="best of this many runs")
    ap.add_argument("--methods", nargs="+", default=["raster", "scatter"])
    ap.add_argument("--keep", action="store_true", help="keep the synthetic run files")
    args = ap.parse_args()

    records = []
    for target in args.sizes:
        run = OUT_DIR / f"render_speed_{target}.h5"
        n = write_run(run, target)
        for method in args.methods:
            times = []
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                png = viz.plot_frame(run, out=run.with_suffix(f".{method}.png"), method=method)
                times.append(time.perf_counter() - t0)
            records.append(
                dict(
                    n_particles=n,
                    seconds=min(times),
                    method=method,
                    field="speed",
                    image=str(png.relative_to(ROOT)),
                    all_seconds=times,
                    repeat=args.repeat,
                    python=platform.python_version(),
                    machine=platform.machine(),
                )
            )
            print(f"  {method:8s} n={n:>9,d}  best {min(times):.3f} s", flush=True)
        if not args.keep:
            run.unlink()

    print()
    print(f"{'n_particles':>12s} {'method':>8s} {'seconds':>9s}")
    for r in records:
        print(f"{r['n_particles']:>12,d} {r['method']:>8s} {r['seconds']:>9.3f}")
    out = OUT_DIR / "render_speed.json"
    out.write_text(json.dumps(records, indent=2) + "\n")
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
