"""``torchsph report RUN``: the run's time series as grouped panels with units (PNG).

Each panel is one quantity with its units, its related columns as curves of one panel (the
wall time of a step and of its set-up; the linear-system rows: unknowns, Dirichlet surface
rows, pinned isolated rows; the four wall pressure sensors; the four water-level gauges), in
the order: time stepping, linear solver, flow, probes, then any column the report does not
know (titled by its name, with its ``units`` attribute). Columns that do not change over the
run (a solver that always converged, a constant fluid mass, no particles lost) get no panel:
the figure's footnote lists their values. Step counters get none. Where the run has no
``/diagnostics`` the kinetic energy, fluid mass (or count) and fastest fluid speed come from
the frames. Probe columns without a ``units`` attribute take them from their name (``S1``:
pressure [Pa]; ``H1``, ``front``: length [m]).
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import yaml

from .figure import matplotlib_agg, save_figure
from .source import Run, open_run

__all__ = ["frame_series", "panels", "report", "series_curves"]

#: panel key -> (title, units, log scale); the report's panel order
PANELS: dict[str, tuple[str, str, bool]] = {
    "dt": ("time step dt", "s", True),
    "wall": ("linear-solve wall time per step", "s", True),
    "iterations": ("linear-solver iterations per step", "", False),
    "residual": ("final relative residual of the linear solve", "", True),
    "rows": ("linear-system rows", "particles", False),
    "beta": ("VMS stabilisation beta", "", False),
    "op_fallback": ("particles on the fallback operators", "particles", False),
    "failures": ("solver failures (cumulative)", "steps", False),
    "ke": ("kinetic energy of the fluid", "J", False),
    "speed": ("max fluid speed", "m/s", False),
    "mass": ("fluid mass", "kg", False),
    "fluid": ("fluid particles", "particles", False),
    "removed": ("fluid particles removed", "particles", False),
    "pressure": ("wall pressure sensors", "Pa", False),
    "level": ("water-level gauges", "m", False),
    "front": ("surge front position", "m", False),
}
#: column name -> (panel key, curve label)
COLUMNS: dict[str, tuple[str, str]] = {
    "dt": ("dt", "dt"),
    "seconds": ("wall", "solve (total)"),
    "solve_seconds": ("wall", "Krylov iterations"),
    "setup_seconds": ("wall", "preconditioner set-up"),
    "iterations": ("iterations", "iterations"),
    "iters": ("iterations", "iterations"),
    "residual": ("residual", "residual"),
    "residuals": ("residual", "residual"),
    "unknowns": ("rows", "unknowns"),
    "dirichlet": ("rows", "Dirichlet (free surface)"),
    "isolated": ("rows", "pinned (isolated)"),
    "n_dirichlet": ("rows", "Dirichlet (free surface)"),
    "n_pinned": ("rows", "pinned (isolated)"),
    "beta": ("beta", "beta"),
    "operator_fallback": ("op_fallback", "fallback operators"),
    "converged": ("failures", "not converged"),
    "fallback": ("failures", "fallback solves"),
    "kinetic_energy": ("ke", "kinetic energy"),
    "ke": ("ke", "kinetic energy"),
    "max_speed": ("speed", "max speed"),
    "vmax": ("speed", "max speed"),
    "mass": ("mass", "mass"),
    "nfluid": ("fluid", "fluid particles"),
    "n_lost": ("removed", "lost"),
    "n_spray": ("removed", "spray"),
    "front": ("front", "front"),
}
_SKIP = ("t", "step")  # the time axis and step counters
_MULTI = ("wall", "rows", "failures", "removed", "pressure", "level")  # curves named in a legend
_FLAGS = ("converged", "fallback")  # per-step flags (bool, or 0/1 integers)


def _probe_panel(name: str, units: str | None) -> str:
    """The panel of probe column ``name``: by its ``units`` attribute, else by its name."""
    if units:
        return {"Pa": "pressure", "m": "level"}.get(units, f"units:{units}")
    if re.fullmatch(r"[SP]\d+", name):
        return "pressure"
    if re.fullmatch(r"H\d+", name):
        return "level"
    return COLUMNS.get(name, ("", ""))[0] or f"col:{name}"


def series_curves(run: Run, group: str) -> list[dict]:
    """The numeric 1-D (or 2-D: one curve per column) columns of ``/<group>`` against its
    ``t`` [s]: dicts ``name, group, panel, label, x, y, raw`` (``raw`` the stored values; a
    flag column's ``y`` is its cumulative count of failures)."""
    cols = run.series(group)
    units = run.units(group)
    t = np.asarray(cols["t"], dtype=float).reshape(-1) if "t" in cols else None
    out = []
    for n, d in cols.items():
        if n in _SKIP or d.dtype.kind not in "biuf" or d.ndim not in (1, 2) or not d.shape[0]:
            continue
        raw = np.asarray(d)
        y = raw.astype(float)
        if n in _FLAGS or raw.dtype.kind == "b":  # a flag: cumulative count of failing steps
            bad = raw == 0 if n == "converged" else raw != 0
            y = np.cumsum(bad, axis=0).astype(float)
        x = t if t is not None and len(t) == y.shape[0] else np.arange(y.shape[0], dtype=float)
        if group == "probes":
            key, label = _probe_panel(n, units.get(n)), n
        else:
            key, label = COLUMNS.get(n, (f"col:{n}", n))
        out.append(
            dict(name=n, group=group, panel=key, label=label, units=units.get(n), x=x, y=y, raw=raw)
        )
    return out


def frame_series(run: Run) -> list[dict]:
    """Kinetic energy [J] (or 0.5 mean |v|^2 [J/kg] without masses), fluid mass [kg] (or the
    fluid particle count) and max fluid speed [m/s] per frame, as :func:`series_curves`."""
    t, ke, mass, nf, vmax = [], [], [], [], []
    have_mass = True
    for i, fr in enumerate(run.frames):
        g = run.frame(i, ("v", "kind", "m", "mass"))
        v = np.asarray(g["v"], dtype=float) if "v" in g else None
        kind = np.asarray(g["kind"]).reshape(-1) if "kind" in g else np.zeros(run.n_particles(i))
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
    x = np.asarray(t, float)

    def curve(name, y, units=None):
        key, label = COLUMNS[name]
        y = np.asarray(y, float)
        return dict(name=name, group="frames", panel=key, label=label, units=units, x=x, y=y, raw=y)

    out = []
    if ke:
        out.append(curve("ke", ke, None if have_mass else "J/kg"))
        out.append(curve("vmax", vmax))
    out.append(curve("mass", mass) if have_mass else curve("nfluid", nf))
    return out


def _is_constant(raw: np.ndarray) -> bool:
    """All rows equal (floats to 1e-9 relative: a fluid mass summed in another order)."""
    if raw.shape[0] < 2:
        return False
    if raw.dtype.kind == "f":
        return bool(np.allclose(raw, raw[:1], rtol=1e-9, atol=0.0, equal_nan=True))
    return bool(np.all(raw == raw[:1]))


def _value(c: dict) -> str:
    v = c["raw"].reshape(c["raw"].shape[0], -1)[0]
    s = ", ".join(str(bool(a)) if c["raw"].dtype.kind == "b" else f"{a:.4g}" for a in v)
    units = c["units"] or PANELS.get(c["panel"], ("", "", False))[1]
    if c["raw"].dtype.kind == "b" or units in ("particles", "steps"):
        units = ""
    return f"{c['name']} = {s}" + (f" {units}" if units else "")


def panels(run: Run) -> tuple[list[dict], list[str]]:
    """The report's panels in :data:`PANELS` order (then unknown columns), each ``key,
    title, units, log, curves, groups``, and the constant columns as ``name = value units``."""
    curves = series_curves(run, "solver") + series_curves(run, "diagnostics")
    if not any(c["group"] == "diagnostics" for c in curves):
        curves += frame_series(run)
    curves += series_curves(run, "probes")
    out: dict[str, dict] = {}
    constant, seen = [], set()
    for c in curves:
        if (c["panel"], c["label"]) in seen:  # dt in both /solver and /diagnostics
            continue
        seen.add((c["panel"], c["label"]))
        if _is_constant(c["raw"]):
            constant.append(_value(c))
            continue
        title, units, log = PANELS.get(c["panel"], (c["name"], c["units"] or "", False))
        if c["panel"].startswith("units:"):
            title = f"{c['group']} [{units}]"
        if c["panel"] == "ke" and c["units"]:
            title, units = "specific kinetic energy 0.5 mean |v|^2", c["units"]
        p = out.setdefault(
            c["panel"], dict(key=c["panel"], title=title, units=units, log=log, curves=[])
        )
        p.setdefault("groups", set()).add(c["group"])
        p["curves"].append((c["label"], c["x"], c["y"], c["name"]))
    names = list(COLUMNS)
    for p in out.values():  # curves in COLUMNS order (a series group stores them by name)
        p["curves"].sort(key=lambda c: names.index(c[3]) if c[3] in names else 99)
        p["curves"] = [c[:3] for c in p["curves"]]
    order = list(PANELS)
    ps = sorted(out.values(), key=lambda p: order.index(p["key"]) if p["key"] in order else 99)
    return ps, constant


def _draw(ax, p: dict, t_end: float) -> None:
    """One panel: its curves, log scale where asked and positive, the legend outside."""
    n = 0
    for label, x, y in p["curves"]:
        ys = y if y.ndim == 2 else y[:, None]
        for j in range(ys.shape[1]):
            ax.plot(x, ys[:, j], lw=0.9, label=label if ys.shape[1] == 1 else f"{label}[{j}]")
            n += 1
    lo = min(np.nanmin(c[2]) for c in p["curves"])
    hi = max(np.nanmax(c[2]) for c in p["curves"])
    if p["log"] and lo > 0 and hi > 10.0 * lo:  # log where positive and over a decade
        ax.set_yscale("log")
    else:
        ax.ticklabel_format(axis="y", useOffset=False)
    ax.set_ylabel(f"[{p['units']}]" if p["units"] else "", fontsize=8)
    ax.set_title(p["title"], fontsize=9, loc="left", pad=11)  # room for an offset ("1e-5")
    ax.set_title(
        ", ".join(f"/{g}" for g in sorted(p["groups"])),
        fontsize=7,
        loc="right",
        color="0.5",
        pad=11,
    )
    if np.isfinite(t_end) and t_end > 0:
        ax.set_xlim(0.0, t_end)
    ax.grid(True, alpha=0.3)
    ax.tick_params(labelsize=8)
    if n > 1 or p["key"] in _MULTI:  # beside the axes: a legend never covers a curve
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)


def _run_title(run: Run, t_end: float) -> str:
    """``scene (scheme, dx = 0.02 m): file, 71 frames to t = 1.4 s``."""
    try:
        cfg = yaml.safe_load(run.file.config or "") or {}
    except yaml.YAMLError:
        cfg = {}
    what = []
    if isinstance(cfg, dict):
        sch, sc = cfg.get("scheme"), cfg.get("scene")
        if isinstance(sch, dict) and "name" in sch:
            what.append(str(sch["name"]))
        if isinstance(sc, dict) and "dx" in sc:
            what.append(f"dx = {float(sc['dx']):g} m")
    head = run.scene + (f" ({', '.join(what)})" if what else "")
    name = run.path.name if run.file.ranks == 1 else f"{run.stem} ({run.file.ranks} rank files)"
    return f"{head}: {name}, {len(run.frames)} frames to t = {t_end:.4g} s"


def report(path, out=None, *, dpi: int = 120) -> Path:
    """One PNG of the run's time series, grouped panels with units against t [s] (see the
    module docstring); never empty (falls back to per-frame series)."""
    with open_run(path) as run:
        ps, constant = panels(run)
        if out is None:
            out = run.path.with_name(f"{run.stem}_report.png")
        out = Path(out)
        t_end = max((fr.t for fr in run.frames if np.isfinite(fr.t)), default=float("nan"))
        title = _run_title(run, t_end)

    _, Figure, FigureCanvasAgg = matplotlib_agg()
    ncol = 1 if len(ps) <= 1 else 2
    nrow = max(1, math.ceil(len(ps) / ncol))
    fig = Figure(figsize=(6.5 * ncol, 2.3 * nrow + 1.0), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrow, ncol, squeeze=False, sharex=True).ravel()
    for ax, p in zip(axes, ps, strict=False):
        _draw(ax, p, t_end)
    for ax in axes[len(ps) :]:
        ax.set_visible(False)
    for ax in axes[max(0, len(ps) - ncol) : len(ps)]:
        ax.set_xlabel("t [s]")
        ax.xaxis.set_tick_params(labelbottom=True)
    fig.suptitle(title, fontsize=11)
    if constant:
        lines, line = [], "constant over the run:"
        for c in constant:
            if len(line) + len(c) > 60 * ncol:
                lines.append(line)
                line = "   "
            line += f"  {c};"
        lines.append(line.rstrip(";"))
        fig.supxlabel("\n".join(lines), fontsize=8, color="0.3", ha="left", x=0.01)
    save_figure(fig, out)
    return out
