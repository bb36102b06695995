"""The Lobovsky et al. (2014) dam-break metrics of several runs in one table and one plot.

For each run folder (or .h5) computes the comparison metrics (``torchsph.validate``), then
writes one row per run: scheme, dx, span, wall time, steps, solver iterations, particles
removed, the first-impact peak P* at S1-S4 (in band?), the S1 first-impact t*, the impact
impulses S1-S4 and the gauge RMS h/H over t* <= 8 and t* <= 5.5; a plot of the targets against
dx per scheme (S1-S3 impact peaks over their bands' tops, the first-impact error, impulses
over the experiment's, gauge RMS).

    python benchmarks/lobovsky_table.py runs/isph_0.01_cond10 runs/vms_0.005_mg ... \\
        [--wall runs/vms_0.005_mg=4282] [--out lobovsky_table]

Wall time comes from the run file's ``/segments`` (every process that advanced the run) where
they cover it from step 0; files written before segments were recorded have none (or only
the later processes'): ``--wall RUN=SECONDS`` supplies it (from the run's log, the ``... steps
to t = ... s in S s`` line; it wins over ``/segments``) and the table marks it so.
Writes runs/bench/<out>.csv, .json, .md and .png; prints the markdown table.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path

from torchsph import validate

SENSORS = ("S1", "S2", "S3", "S4")
GAUGES = ("H1", "H2", "H3", "H4")


def row(run: Path, wall: float | None) -> dict:
    """One table row: the run's metrics over its span and over t* <= 5.5."""
    m = validate.metrics(run)
    early = validate.metrics(run, t_star_max=5.5)
    r = m["run_summary"]
    sv = r.get("solver", {})
    out = {
        "run": str(run),
        "scheme": m["scheme"],
        "dx": m["dx"],
        "t_star_end": round(m["t_star_end"], 3),
        # an explicit --wall wins; /segments only where it covers the run from step 0
        "wall_s": wall if wall is not None else (r["wall_seconds"] if r["wall_complete"] else None),
        "wall_from": "log" if wall is not None else ("segments" if r["wall_complete"] else None),
        "steps": r["steps"],
        "iterations_median": sv.get("iterations_median"),
        "iterations_max": sv.get("iterations_max"),
        "converged_fraction": sv.get("converged_fraction"),
        # removed = fluid in the first frame - in the last (the run's own counter beside it)
        "removed": r["n_fluid"] - r["n_fluid_end"] if "n_fluid_end" in r else r.get("n_lost"),
        "n_lost": r.get("n_lost"),
        "n_fluid": r.get("n_fluid"),
    }
    for s in SENSORS:
        v = m["sensors"][s]
        out[f"{s}_impact_peak"] = v["impact_peak_P*"]
        out[f"{s}_in_band"] = v["impact_in_band"]
        out[f"{s}_band_hi"] = v["exp_band_P*"][1]
        out[f"{s}_impulse"] = v["impulse_P*t*"]
        out[f"{s}_exp_impulse"] = v["exp_impulse_P*t*"]
        out[f"{s}_plateau_mean"] = v["plateau_mean_P*"]
        out[f"{s}_plateau_sd"] = v["plateau_sd_P*"]
    s1 = m["sensors"]["S1"]
    out["S1_first_impact"] = s1["first_impact_t*"]
    out["exp_first_impact"] = s1["exp_first_impact_t*"]
    for g in GAUGES:
        out[f"{g}_rms"] = m["gauges"][g]["rms_h/H_mean"]
        out[f"{g}_rms_5.5"] = early["gauges"][g]["rms_h/H_mean"]
    return out


def _f(v, fmt="{:.2f}") -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else fmt.format(v)


def markdown(rows: list[dict]) -> str:
    head = (
        "| scheme | dx [m] | t* end | wall [s] | steps | its median / max | removed | "
        "impact peak P* S1 / S2 / S3 / S4 | S1 first impact t* | impulse S1-S4 | "
        "RMS h/H t* <= 8 | RMS h/H t* <= 5.5 | P* t* 2.8-3.7 mean / sd S1, S2, S3 |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        peaks = " / ".join(
            _f(r[f"{s}_impact_peak"]) + (" (in)" if r[f"{s}_in_band"] else "") for s in SENSORS
        )
        wall = _f(r["wall_s"], "{:,.0f}") + (" (log)" if r["wall_from"] == "log" else "")
        lost = "-"
        if r["removed"] is not None:
            lost = f"{r['removed']:,}"
            if r["n_fluid"]:
                lost += f" ({100 * r['removed'] / r['n_fluid']:.1f} %)"
        lines.append(
            f"| {r['scheme']} | {r['dx']:g} | {r['t_star_end']:.2f} | {wall} | "
            f"{_f(r['steps'], '{:,}')} | "
            f"{_f(r['iterations_median'], '{:g}')} / {_f(r['iterations_max'], '{}')} | {lost} | "
            f"{peaks} | {_f(r['S1_first_impact'], '{:.3f}')} | "
            + " / ".join(_f(r[f"{s}_impulse"]) for s in SENSORS)
            + " | "
            + " / ".join(_f(r[f"{g}_rms"], "{:.3f}") for g in GAUGES)
            + " | "
            + " / ".join(_f(r[f"{g}_rms_5.5"], "{:.3f}") for g in GAUGES)
            + " | "
            + ", ".join(
                _f(r[f"{s}_plateau_mean"]) + " / " + _f(r[f"{s}_plateau_sd"]) for s in SENSORS[:3]
            )
            + " |"
        )
    return "\n".join(lines)


def plot(rows: list[dict], png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 4, figsize=(16, 4))
    schemes = sorted({r["scheme"] for r in rows})
    marks = dict(zip(("S1", "S2", "S3"), ("o", "s", "^")))
    for k, sch in enumerate(schemes):
        rs = sorted((r for r in rows if r["scheme"] == sch), key=lambda r: r["dx"])
        dx = [1e3 * r["dx"] for r in rs]
        c = f"C{k}"
        for s, mk in marks.items():  # ratios: impact peak / band top, impulse / experiment's
            for a, num, den in (
                (ax[0], "impact_peak", "band_hi"),
                (ax[2], "impulse", "exp_impulse"),
            ):
                ratio = [(r[f"{s}_{num}"] or math.nan) / r[f"{s}_{den}"] for r in rs]
                a.plot(dx, ratio, marker=mk, color=c, label=f"{sch} {s}")
        ax[1].plot(
            dx,
            [(r["S1_first_impact"] or math.nan) - r["exp_first_impact"] for r in rs],
            marker="o",
            color=c,
            label=sch,
        )
        for g, mk in zip(GAUGES[1:], ("o", "s", "^")):
            ax[3].plot(dx, [r[f"{g}_rms"] for r in rs], marker=mk, color=c, label=f"{sch} {g}")
            ax[3].plot(dx, [r[f"{g}_rms_5.5"] for r in rs], marker=mk, color=c, ls=":", alpha=0.6)
    ax[0].axhline(1.0, color="k", lw=0.8)
    ax[0].set(ylabel="impact peak / band top (<= 1 wanted)", yscale="log")
    ax[1].axhspan(-0.1, 0.1, color="0.85")
    ax[1].set(ylabel="S1 first impact t* - experiment (|.| <= 0.1 wanted)")
    ax[2].axhline(1.0, color="k", lw=0.8)
    ax[2].set(ylabel="impact impulse / experiment's")
    ax[3].axhline(0.05, color="k", lw=0.8)
    ax[3].set(ylabel="gauge RMS h/H (solid t* <= 8, dotted <= 5.5)")
    ticks = sorted({1e3 * r["dx"] for r in rows})
    for a in ax:
        a.set_xlabel("dx [mm]")
        a.set_xscale("log")
        a.set_xticks(ticks, [f"{t:g}" for t in ticks])
        a.minorticks_off()
    ax[0].legend(fontsize=6, ncol=2)
    ax[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="run folders or .h5 files")
    ap.add_argument(
        "--wall",
        action="append",
        default=[],
        metavar="RUN=SECONDS",
        help="wall time of a run without /segments (from its log)",
    )
    ap.add_argument("--out", default="lobovsky_table", help="file stem under runs/bench")
    a = ap.parse_args(argv)
    walls = {}
    for item in a.wall:
        name, sep, sec = item.partition("=")
        if not sep:
            ap.error(f"--wall {item!r}: expected RUN=SECONDS")
        walls[str(Path(name))] = float(sec)
    unknown = set(walls) - {str(Path(r)) for r in a.runs}
    if unknown:
        ap.error(
            f"--wall for {sorted(unknown)}: not among the runs given ({[str(r) for r in a.runs]})"
        )
    rows = [row(r, walls.get(str(Path(r)))) for r in a.runs]
    out = Path("runs/bench")
    out.mkdir(parents=True, exist_ok=True)
    stem = out / a.out
    with open(f"{stem}.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    Path(f"{stem}.json").write_text(json.dumps(rows, indent=2))
    md = markdown(rows)
    Path(f"{stem}.md").write_text(md + "\n")
    plot(rows, Path(f"{stem}.png"))
    print(md)
    print(f"wrote {stem}.csv, .json, .md, .png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
