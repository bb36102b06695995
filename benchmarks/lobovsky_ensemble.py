"""Lobovsky dam break as an ensemble: the first-impact spread beside the experiment's.

The experiment's peak band is the spread of 100 repetitions (Lobovsky et al. 2014, 2.5-97.5 %);
one run's impact peak is not reproducible (issue 26: ISPH at 5 mm gave S1 5.48 on one thread,
8.14 on two). This runs ``--members`` copies of the dam break, each with its fluid particles
displaced by a uniform random offset in [-d, d] dx per coordinate (``--disorder`` d, default
1e-3; seed ``--seed`` + member), and reports per sensor S1-S4 the median and 2.5-97.5 % band
over the members of

- the first-impact peak P* (peak of the 1 ms moving average within t* in [2, 3.4]) beside the
  experiment's median and 100-run band, whether the bands overlap and the median is inside;
- the impact impulse (integral of P* over t* in [2, 3.4]) beside the representative run's;
- the first-impact time t* (P* > 0.5) beside the representative run's.

Per member metrics come from :func:`torchsph.validate.metrics` (the same numbers as
``python -m torchsph.validate lobovsky RUN``). The dam_break scene has no ``disorder`` /
``seed`` keys, so members are run through the Python API (``Simulation.from_config``, the
initial state displaced here, ``RunWriter``) into run folders
``runs/bench/lobovsky_ensemble/<scheme>_<dx>/<member>`` readable by the validation tool; a
member that fails is recorded (its error), not fatal. Writes runs/bench/lobovsky_ensemble.json
and .png (``--out`` for another stem).

    .venv/bin/python benchmarks/lobovsky_ensemble.py --scheme wcsph --dx 0.02 --members 10
    .venv/bin/python benchmarks/lobovsky_ensemble.py --scheme isph --dx 0.02 --members 10 \
        --set scheme.dt=1e-4
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import time
import traceback
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from torchsph import validate as lv  # noqa: E402
from torchsph.cli import compose  # noqa: E402
from torchsph.config.validate import validate  # noqa: E402
from torchsph.io.writer import RunWriter  # noqa: E402
from torchsph.simulation import Simulation  # noqa: E402

OUT = ROOT / "runs" / "bench" / "lobovsky_ensemble"
SENSORS = tuple(lv.PEAK_STATS_MBAR)
QUANTITIES = {  # ensemble quantity -> the key of validate.metrics' sensor entry
    "impact_peak": "impact_peak_P*",
    "impulse": "impulse_P*t*",
    "first_impact_t": "first_impact_t*",
}


# ---------------------------------------------------------------- statistics (pure)
def band(values, q: tuple[float, float] = (2.5, 97.5)) -> dict:
    """Median and percentile band (linear interpolation, ``numpy.percentile``) of the finite
    values among ``values`` (None / NaN: failed members, left out). Empty: all None."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if v.size == 0:
        return {"n": 0, "median": None, "lo": None, "hi": None, "min": None, "max": None}
    lo, med, hi = np.percentile(v, [q[0], 50.0, q[1]])
    return {
        "n": int(v.size),
        "median": float(med),
        "lo": float(lo),
        "hi": float(hi),
        "min": float(v.min()),
        "max": float(v.max()),
    }


def against(stats: dict, exp_lo: float, exp_hi: float) -> dict:
    """Whether the ensemble band [lo, hi] overlaps the experiment's [exp_lo, exp_hi], whether
    its median lies inside it, and by how much the median misses it (0 inside; signed, in the
    quantity's units: > 0 above the band)."""
    if stats["n"] == 0:
        return {"overlap": None, "median_in": None, "median_miss": None}
    med = stats["median"]
    miss = med - exp_hi if med > exp_hi else (med - exp_lo if med < exp_lo else 0.0)
    return {
        "overlap": bool(stats["lo"] <= exp_hi and stats["hi"] >= exp_lo),
        "median_in": bool(exp_lo <= med <= exp_hi),
        "median_miss": float(miss),
    }


def summarise(members: list[dict | None]) -> dict:
    """Per sensor and quantity the ensemble's band (:func:`band`) beside the experiment's, from
    the members' :func:`torchsph.validate.metrics` dicts (None: a failed member).

    Peak: the experiment's median and 100-run 2.5-97.5 % band (``validate.PEAK_STATS_MBAR``)
    with :func:`against`; impulse and first impact: the representative experimental run's
    value (from the members' metrics) and the ensemble median's relative / absolute
    difference from it."""
    ok = [m for m in members if m is not None]
    out = {}
    for s in SENSORS:
        med, lo, hi = (x / lv.RHO_G_H_MBAR for x in lv.PEAK_STATS_MBAR[s])
        rows = {q: band([m["sensors"][s][key] for m in ok]) for q, key in QUANTITIES.items()}
        rows["impact_peak"].update(
            exp_median=med, exp_lo=lo, exp_hi=hi, **against(rows["impact_peak"], lo, hi)
        )
        for q, key, rel in (
            ("impulse", "exp_impulse_P*t*", True),
            ("first_impact_t", "exp_first_impact_t*", False),
        ):
            ref = ok[0]["sensors"][s][key] if ok else None
            r = rows[q]
            r["exp_run"] = ref
            d = None if ref is None or r["median"] is None else r["median"] - ref
            r["median_minus_exp" if not rel else "median_rel_exp"] = (
                None if d is None else (d / ref if rel else d)
            )
        out[s] = rows
    return out


# ---------------------------------------------------------------- members
def overrides(scheme: str, dx: float, t_star_max: float, extra: list[str]) -> list[str]:
    """The member's config overrides (docs/validation.md's run, to t* = ``t_star_max``):
    probes every step, frames only at the ends, one thread; ``extra`` last (wins)."""
    t_end = t_star_max * math.sqrt(0.3 / 9.81) * 1.0001  # H = 0.3 m, g = 9.81: the scene's
    dt = [] if scheme == "wcsph" else ["scheme.dt=1e-4"]  # the report's fixed implicit step
    return [
        "scene=dam_break",
        f"scheme={scheme}",
        f"scene.dx={dx}",
        f"scene.t_end={t_end:.6g}",
        *dt,
        "neighbours.skin=0.3",
        "runtime.threads=1",
        "output.every=0",
        "output.checkpoint_every=0",
        "output.probe_every=0",
        "output.picture=false",
        *extra,
    ]


def displaced(state, dx: float, disorder: float, seed: int):
    """A new state whose fluid positions are moved by U(-disorder, disorder) dx per
    coordinate (float64 draws from a CPU generator seeded ``seed``: the same on any device)."""
    gen = torch.Generator(device="cpu").manual_seed(seed)
    noise = (torch.rand(state.x.shape, generator=gen, dtype=torch.float64) * 2 - 1) * disorder * dx
    noise = noise.to(device=state.x.device, dtype=state.x.dtype)
    return state.replace(x=state.x + noise * state.fluid.unsqueeze(1).to(state.x.dtype))


def run_member(job: dict) -> dict:
    """One member: the run into ``job['dir']`` and its validate.metrics (or its error)."""
    run_dir = Path(job["dir"])
    rec = {"member": job["member"], "seed": job["seed"], "dir": str(run_dir)}
    t0 = time.perf_counter()
    try:
        shutil.rmtree(run_dir, ignore_errors=True)
        run_dir.mkdir(parents=True)
        c = validate(compose(job["overrides"]))
        torch.set_num_threads(max(1, c["runtime"]["threads"]))
        torch.manual_seed(c["runtime"]["seed"])
        sim = Simulation.from_config(c)
        state = displaced(sim.initial_state(), c["scene"]["dx"], job["disorder"], job["seed"])
        meta = {"scene": "dam_break", "scheme": c["scheme"]["name"], "dx": c["scene"]["dx"]}
        meta |= {"ensemble_disorder_dx": job["disorder"], "ensemble_seed": job["seed"]}
        writer = RunWriter(
            run_dir / "dam_break.h5",
            config_yaml=OmegaConf.to_yaml(OmegaConf.create(c)),
            metadata=meta,
        )
        try:
            state, _ = sim.run(state, t_end=c["scene"]["t_end"], writer=writer, every=0.0)
        finally:
            writer.close(consolidate=True)
        rec["metrics"] = lv.metrics(run_dir, t_star_max=job["t_star_max"])
        rec["x_end_checksum"] = float(state.x[state.fluid].double().sum())
    except Exception as exc:  # a failed member is a result, not the end of the ensemble
        rec["error"] = f"{type(exc).__name__}: {exc}"
        rec["traceback"] = traceback.format_exc(limit=4)
        rec["metrics"] = None
    rec["wall_s"] = time.perf_counter() - t0
    return rec


def run_ensemble(args) -> dict:
    """All members (``args.jobs`` at once in spawned processes), then the summary."""
    tag = f"{args.scheme}_{args.dx:g}"
    ov = overrides(args.scheme, args.dx, args.t_star_max, list(args.set))
    jobs = [
        {
            "member": k,
            "seed": args.seed + k,
            "disorder": args.disorder,
            "overrides": ov,
            "t_star_max": args.t_star_max,
            "dir": str(Path(args.runs) / tag / f"{k:02d}"),
        }
        for k in range(args.members)
    ]
    t0 = time.perf_counter()
    if args.jobs <= 1:
        recs = [run_member(j) for j in jobs]
    else:
        with ProcessPoolExecutor(args.jobs, mp_context=get_context("spawn")) as pool:
            recs = list(pool.map(run_member, jobs))
    wall = time.perf_counter() - t0
    ok = [r["metrics"] for r in recs if r["metrics"] is not None]
    return {
        "scheme": args.scheme,
        "dx": args.dx,
        "members": args.members,
        "failed": [r["member"] for r in recs if r["metrics"] is None],
        "disorder_dx": args.disorder,
        "seeds": [j["seed"] for j in jobs],
        "t_star_max": args.t_star_max,
        "overrides": ov,
        "jobs": args.jobs,
        "wall_s": wall,
        "member_wall_s": [r["wall_s"] for r in recs],
        "summary": summarise(ok),
        "member_results": [
            {k: v for k, v in r.items() if k != "metrics"}
            | ({"sensors": per_sensor(r["metrics"])} if r["metrics"] is not None else {})
            for r in recs
        ],
    }


def per_sensor(m: dict) -> dict:
    """The member's ensemble quantities per sensor (and its gauge RMS h/H)."""
    out = {s: {q: m["sensors"][s][key] for q, key in QUANTITIES.items()} for s in SENSORS}
    out["gauges_rms_h/H"] = {g: v["rms_h/H_mean"] for g, v in m["gauges"].items()}
    return out


# ---------------------------------------------------------------- table, plot, main
def table(res: dict) -> str:
    """Markdown table of the summary: per sensor the three quantities beside the experiment."""
    head = (
        f"{res['scheme']} dx = {res['dx']:g} m, {res['members'] - len(res['failed'])}/"
        f"{res['members']} members, disorder {res['disorder_dx']:g} dx, t* <= "
        f"{res['t_star_max']:g}, {res['wall_s']:.0f} s\n\n"
        "| sensor | peak P* median [2.5, 97.5] | exp median [band] | overlap | median in |"
        " impulse median [band] | exp run | t* median [band] | exp run |\n"
        "|---|---|---|---|---|---|---|---|---|\n"
    )

    def f(x, fmt=".3g"):
        return "-" if x is None else format(x, fmt)

    rows = []
    for s, r in res["summary"].items():
        p, i, t = r["impact_peak"], r["impulse"], r["first_impact_t"]
        rows.append(
            f"| {s} | {f(p['median'])} [{f(p['lo'])}, {f(p['hi'])}] | {p['exp_median']:.3g} "
            f"[{p['exp_lo']:.3g}, {p['exp_hi']:.3g}] | {p['overlap']} | {p['median_in']} | "
            f"{f(i['median'])} [{f(i['lo'])}, {f(i['hi'])}] | {f(i['exp_run'])} | "
            f"{f(t['median'], '.4g')} [{f(t['lo'], '.4g')}, {f(t['hi'], '.4g')}] | "
            f"{f(t['exp_run'], '.4g')} |"
        )
    return head + "\n".join(rows) + "\n"


def plot(res: dict, png: Path) -> None:
    """Three panels (peak P*, impulse, first-impact t*) per sensor: members as dots, the
    ensemble's 2.5-97.5 % band as a bar with its median, the experiment in black (band for
    the peak, the representative run for the others)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    names = {
        "impact_peak": "first-impact peak P*",
        "impulse": "impulse  [P* t*]",
        "first_impact_t": "first impact t*",
    }
    members = [m["sensors"] for m in res["member_results"] if "sensors" in m]
    for a, (q, title) in zip(axes, names.items()):
        for k, s in enumerate(SENSORS):
            r = res["summary"][s][q]
            vals = [m[s][q] for m in members if m[s][q] is not None]
            a.plot(np.full(len(vals), k - 0.1), vals, ".", color="C0", alpha=0.6)
            if r["n"]:
                a.errorbar(
                    k - 0.1,
                    r["median"],
                    yerr=[[r["median"] - r["lo"]], [r["hi"] - r["median"]]],
                    fmt="o",
                    color="C3",
                    capsize=4,
                    label="model 2.5-97.5 %" if k == 0 else None,
                )
            if q == "impact_peak":
                a.errorbar(
                    k + 0.1,
                    r["exp_median"],
                    yerr=[[r["exp_median"] - r["exp_lo"]], [r["exp_hi"] - r["exp_median"]]],
                    fmt="s",
                    color="black",
                    capsize=4,
                    label="experiment (100 runs)" if k == 0 else None,
                )
            elif r["exp_run"] is not None:
                a.plot(
                    k + 0.1,
                    r["exp_run"],
                    "kx",
                    ms=8,
                    label="experiment (repr. run)" if k == 0 else None,
                )
        if q == "impact_peak":
            a.set_yscale("log")  # a model peak may be several times the experiment's
        a.set_xticks(range(len(SENSORS)), SENSORS)
        a.set_title(title)
        a.legend(fontsize=7)
    fig.suptitle(
        f"Lobovsky ensemble: {res['scheme']} dx = {res['dx']:g} m, "
        f"{res['members'] - len(res['failed'])} members, disorder {res['disorder_dx']:g} dx"
    )
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scheme", default="wcsph")
    ap.add_argument("--dx", type=float, default=0.02)
    ap.add_argument("--members", type=int, default=10)
    ap.add_argument(
        "--t-star-max", type=float, default=4.0, help="run to this t* (>= 3.4: the impulse window)"
    )
    ap.add_argument(
        "--disorder", type=float, default=1e-3, help="initial displacement, fraction of dx"
    )
    ap.add_argument("--seed", type=int, default=0, help="member k uses seed + k")
    ap.add_argument("--set", action="append", default=[], help="extra override (repeatable)")
    ap.add_argument("--jobs", type=int, default=1, help="members in parallel processes")
    ap.add_argument("--runs", default=str(OUT), help="folder of the members' run folders")
    ap.add_argument("--out", default=str(OUT), help="stem of the .json and .png")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse(argv)
    res = run_ensemble(args)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(res, indent=1))
    plot(res, out.with_suffix(".png"))
    print(table(res))
    for r in res["member_results"]:
        if "error" in r:
            print(f"member {r['member']} failed: {r['error']}")
    print(f"wrote {out.with_suffix('.json')} and .png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
