"""``torchsph report RUN``: the run's time series as panels (PNG).

Panels: every numeric column of ``/solver`` and ``/diagnostics`` against their ``t`` (``dt``
once), or where the run has no diagnostics the kinetic energy, the fluid mass (or count) and the
fastest fluid speed per frame; the ``/probes`` columns grouped by units (one panel per unit).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .figure import matplotlib_agg, save_figure
from .source import Run, open_run

__all__ = ["frame_series", "probe_panels", "report", "series_panels"]

_SERIES = {
    # name -> (label, log-scale)
    "dt": ("time step dt [s]", True),
    "iterations": ("solver iterations per step", False),
    "iters": ("solver iterations per step", False),
    "residual": ("final residual per step", True),
    "residuals": ("final residual per step", True),
    "seconds": ("wall time per step [s]", True),
    "kinetic_energy": ("kinetic energy [J]", False),
    "mass": ("total mass [kg]", False),
}


def series_panels(run: Run, group: str) -> list[dict]:
    """1-D (or 2-D, one curve per column) numeric columns of ``/<group>``, against its t."""
    cols = run.series(group)
    units = run.units(group)
    t = None
    if "t" in cols:
        t = np.asarray(cols["t"], dtype=float).reshape(-1)
    out = []
    for n, d in cols.items():
        if n == "t":
            continue
        if d.dtype.kind not in "biuf" or d.ndim not in (1, 2) or d.shape[0] == 0:
            continue
        y = np.asarray(d, dtype=float)
        if t is not None and len(t) == y.shape[0]:
            xs, xl = t, "simulated time [s]"
        else:
            xs, xl = np.arange(y.shape[0]), "step"
        label, log = _SERIES.get(n, (n, False))
        if n not in _SERIES and units.get(n):
            label = f"{n} [{units[n]}]"
        out.append(dict(name=n, group=group, x=xs, xlabel=xl, y=y, label=label, log=log))
    return out


def probe_panels(run: Run) -> list[dict]:
    """All probes with the same units on one panel (e.g. the four pressure sensors)."""
    units_of = run.units("probes")
    panels: dict[tuple, dict] = {}
    for s in series_panels(run, "probes"):
        units = units_of.get(s["name"]) or ""
        key = (units, s["xlabel"], len(s["x"]))
        p = panels.setdefault(
            key,
            dict(
                group="probes",
                x=s["x"],
                xlabel=s["xlabel"],
                curves=[],
                label=f"probes [{units}]" if units else "probes",
                log=False,
            ),
        )
        p["curves"].append((s["name"], s["y"]))
    for p in panels.values():
        if len(p["curves"]) == 1:
            p["label"] = p["label"].replace("probes", f"probe {p['curves'][0][0]}", 1)
    return list(panels.values())


def frame_series(run: Run) -> list[dict]:
    """Kinetic energy, fluid mass (or particle count) and max speed per frame."""
    t, ke, mass, nf, vmax = [], [], [], [], []
    have_mass = True
    for i, fr in enumerate(run.frames):
        g = run.frame(i, ("v", "kind", "m", "mass"))
        v = np.asarray(g["v"], dtype=float) if "v" in g else None
        if "kind" in g:
            kind = np.asarray(g["kind"]).reshape(-1)
        else:
            kind = np.zeros(run.n_particles(i))
        fl = kind == 0
        m = None
        for mn in ("m", "mass"):
            if mn in g:
                m = np.asarray(g[mn], dtype=float).reshape(-1)[fl]
        have_mass &= m is not None
        t.append(fr.t if np.isfinite(fr.t) else i)
        nf.append(int(fl.sum()))
        if v is not None:
            v2 = np.einsum("ij,ij->i", v[fl], v[fl])
            ke.append(0.5 * float(np.sum(m * v2)) if m is not None else 0.5 * float(np.mean(v2)))
            vmax.append(float(np.sqrt(v2.max())) if v2.size else 0.0)
        mass.append(float(m.sum()) if m is not None else np.nan)
    xs = np.asarray(t, float)
    xl = "simulated time [s]" if all(np.isfinite(fr.t) for fr in run.frames) else "frame"
    out = []
    base = dict(group="frames", x=xs, xlabel=xl, log=False)
    if ke:
        lab = (
            "kinetic energy [J]" if have_mass else "specific kinetic energy\n0.5 mean |v|^2 [J/kg]"
        )
        out.append(dict(base, name="ke", y=np.asarray(ke), label=lab))
        out.append(dict(base, name="vmax", y=np.asarray(vmax), label="max fluid speed [m/s]"))
    if have_mass:
        out.append(dict(base, name="mass", y=np.asarray(mass), label="fluid mass [kg]"))
    else:
        out.append(dict(base, name="nfluid", y=np.asarray(nf, float), label="fluid particles"))
    return out


def _panels(run: Run) -> list[dict]:
    """The report's panels in order: solver, diagnostics (or per-frame series), probes."""
    panels = series_panels(run, "solver")
    diag = series_panels(run, "diagnostics")
    if any(p["name"] == "dt" for p in panels):
        diag = [p for p in diag if p["name"] != "dt"]
    panels += diag
    if not diag:
        panels += frame_series(run)
    return panels + probe_panels(run)


def _draw(ax, p: dict) -> None:
    """One panel: its curves (one per column of a 2-D series), log scale where asked."""
    curves = p.get("curves") or [(None, p["y"])]
    for name, y in curves:
        ys = y if y.ndim == 2 else y[:, None]
        for j in range(ys.shape[1]):
            lab = name if ys.shape[1] == 1 else f"{name or p['name']}[{j}]"
            ax.plot(p["x"], ys[:, j], lw=1.0, label=lab)
    if p["log"] and np.nanmin(np.concatenate([c[1].ravel() for c in curves])) > 0:
        ax.set_yscale("log")
    else:
        ax.ticklabel_format(axis="y", useOffset=False)
    ax.set_xlabel(p["xlabel"])
    ax.set_ylabel(p["label"], fontsize=8)
    ax.set_title(f"/{p['group']}", fontsize=8, loc="left")
    ax.grid(True, alpha=0.3)
    if len(curves) > 1 or any(c[1].ndim == 2 for c in curves):
        ax.legend(fontsize=7)


def report(path, out=None, *, dpi: int = 120) -> Path:
    """One PNG with the run's time-series panels; never empty (falls back to frames)."""
    with open_run(path) as run:
        panels = _panels(run)
        if out is None:
            out = run.path.with_name(f"{run.stem}_report.png")
        out = Path(out)
        t_end = max((fr.t for fr in run.frames if np.isfinite(fr.t)), default=float("nan"))
        title = f"{run.scene}: {run.path.name}   ({len(run.frames)} frames, t_end = {t_end:.4g} s)"

        _, Figure, FigureCanvasAgg = matplotlib_agg()
        ncol = 1 if len(panels) == 1 else 2
        nrow = math.ceil(len(panels) / ncol)
        fig = Figure(figsize=(6.0 * ncol, 2.8 * nrow + 0.6), dpi=dpi, layout="constrained")
        FigureCanvasAgg(fig)
        axes = fig.subplots(nrow, ncol, squeeze=False).ravel()
        for ax, p in zip(axes, panels, strict=False):
            _draw(ax, p)
        for ax in axes[len(panels) :]:
            ax.set_visible(False)
        fig.suptitle(title)
        save_figure(fig, out)
    return out
