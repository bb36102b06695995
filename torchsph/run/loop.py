"""The run loop: advance a state to an end time under an output schedule and a failure policy.

One iteration: remove spray -> stable dt (clipped to ``t_end``) -> the step (retried with a
smaller dt under ``on_failure = retry``, :func:`step_with_retry`) -> probes -> the solve record
(``/solver``) -> removal of lost particles and the state check (every ``check_every`` steps
and before a frame) -> frame and diagnostics -> checkpoint. Of the scheme the loop reads
its contract only (``scheme.last_solve``); the step itself goes through the simulation.

Failures: SIGTERM and SIGINT (Ctrl-C) stop the run, saving the last completed step to
``<checkpoint>.interrupted.pt`` (later signals deferred until that save is done,
:class:`StopSignals`). Distributed, a signal only marks the stop: at the next step boundary
the ranks agree on it in the stable-dt reduction they do anyway (no extra collective) and rank
0 saves the gathered state. Any other error saves the last *checked* state with its own step
count, schedule and counters to ``<checkpoint>.failed.pt`` (one per rank when distributed: no
collectives on the failure path), so a restart continues exactly. A checkpoint saved at or
past an earlier run's ``<checkpoint>.interrupted.pt`` in its folder removes that stale file.
"""

from __future__ import annotations

import math
import re
import signal
import threading
import time
import warnings
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

import torch
from tqdm import tqdm

from ..errors import ConfigError, RunInterrupted, SimulationError
from ..io.checkpoint import checkpoint_time, save_checkpoint
from ..io.files import DiskFullError
from ..logs import get as get_logger
from .policy import RunPolicy

LOG = get_logger("run")  # run events (retries, removed files): logged (torchsph.logs)


@dataclass
class RunInfo:
    """What a run did: steps of this call, wall time [s], neighbour builds, final time [s],
    output paths and the step count of the run in all (``total_steps``, restarts included)."""

    steps: int
    seconds: float
    neighbour_builds: int
    t: float
    output: Path | None = None
    checkpoint: Path | None = None
    total_steps: int = 0


@dataclass(frozen=True)
class Schedule:
    """The next output times [s]: frame, checkpoint, probe sample (saved in checkpoints).
    A value: the loop replaces it (``dataclasses.replace``) when an output moved it on."""

    next_frame: float
    next_checkpoint: float
    next_probe: float

    @classmethod
    def start(cls, t: float, saved: dict | None, *, every: float, checkpoint_every: float):
        """The schedule at time t: ``saved`` (a checkpoint's) where given, else the first
        frame and checkpoint one interval after t (never for an interval of 0) and a probe
        sample at t."""
        s = dict(saved or {})
        return cls(
            next_frame=s.get("next_frame", t + every if every > 0 else math.inf),
            next_checkpoint=s.get(
                "next_checkpoint", t + checkpoint_every if checkpoint_every > 0 else math.inf
            ),
            next_probe=s.get("next_probe", t),
        )

    def as_dict(self) -> dict:
        return {
            "next_frame": self.next_frame,
            "next_checkpoint": self.next_checkpoint,
            "next_probe": self.next_probe,
        }


def past(t_next: float, t: float, interval: float, eps: float) -> float:
    """The first time t_next + k interval (k >= 0) later than t + eps."""
    while t_next <= t + eps:
        t_next += interval
    return t_next


def step_with_retry(
    forward, state, dt: float, *, step: int, policy: RunPolicy, on_retry, check=None
):
    """``forward(state, dt)``; under ``policy.on_failure = retry`` a step that raises (solver
    divergence, non-convergence with raise_on_fail, overflow), returns non-finite x, v or p
    or fails ``check(new, step + 1)`` (a SimulationError: particles outside, the blow-up
    guard) is repeated from the same state with dt x ``retry_factor``, up to ``max_retries``
    times; ``on_retry()`` is called before each repeat (count it, drop the neighbour list the
    failed step may have rebuilt or reordered)."""
    if not policy.retry:
        return forward(state, dt)
    last = None
    for attempt in range(policy.max_retries + 1):
        try:
            new = forward(state, dt)
            ok = bool(
                torch.isfinite(new.x).all()
                & torch.isfinite(new.v).all()
                & torch.isfinite(new.p).all()
            )
            if ok and check is not None:
                check(new, step + 1)
            if ok:
                return new
            why = "non-finite fields"
        except (RuntimeError, FloatingPointError, ValueError) as exc:
            last, why = exc, f"{type(exc).__name__}: {str(exc).splitlines()[0][:120]}"
        if attempt == policy.max_retries:
            break
        on_retry()
        LOG.warning(
            "step %d, t = %.6g s: %s; retrying with dt = %.3g s (attempt %d/%d)",
            step + 1,
            state.t,
            why,
            dt * policy.retry_factor,
            attempt + 1,
            policy.max_retries,
        )
        dt *= policy.retry_factor
    raise SimulationError(
        f"step {step + 1}, t = {state.t:.6g} s: still failing after {policy.max_retries} "
        f"retries with dt down to {dt:.3g} s ({why})"
    ) from last


WARN_DT_FACTOR = 2.0  # a fixed dt above this x the stability limit: a warning at the start


def _dt_excess(fixed: float, limit: float) -> str:
    """The sentence naming a fixed dt [s] above the stability limit [s] by their ratio."""
    return (
        f"the fixed time step {fixed:.3g} s (scheme.dt) is {fixed / limit:.3g} x the scheme's "
        f"stability limit {limit:.3g} s (its CFL, viscous and force rules); lower scheme.dt, "
        "or set it to null (the adaptive step)"
    )


def frame_extras(state, writer) -> dict | None:
    """The derived per-frame fields the writer declares in ``derived_fields`` (``speed`` |v|
    [m/s], ``m`` [kg], ``T`` the temperature of ``state.extra['T']``); None when it declares
    none. ConfigError for ``T`` when the scheme carries no temperature."""
    fields = writer.derived_fields
    out = {}
    if "speed" in fields:
        out["speed"] = torch.linalg.vector_norm(state.v, dim=-1)
    if "m" in fields:
        out["m"] = state.m
    if "T" in fields:
        if "T" not in state.extra:
            raise ConfigError(
                "output.fields includes T: this run carries no temperature (scheme=stokes "
                "with scene=convection does); leave T out of output.fields"
            )
        out["T"] = state.extra["T"]
    return out or None


class StopSignals:
    """SIGTERM (schedulers, kill, torchrun passing its own on) and SIGINT (Ctrl-C; also when
    inherited ignored, a run started in the background) raise KeyboardInterrupt once, or with
    ``agree`` (distributed: the ranks must stop at the same step) only set ``requested`` for
    the loop to agree on at the next step boundary; a later signal, and any signal while a
    last checkpoint is saved (:meth:`saving`), is deferred (named in ``deferred``), so that
    save completes. Handlers are installed from the main thread only."""

    def __init__(self, *, agree: bool = False):
        self.previous: dict = {}
        self.stopping = False
        self.agree = agree
        self.requested: str | None = None  # agree: the signal that asked to stop
        self.deferred: list[str] = []

    def install(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        sigs = [signal.SIGTERM]
        if signal.getsignal(signal.SIGINT) in (signal.SIG_IGN, signal.default_int_handler):
            sigs.append(signal.SIGINT)
        for sig in sigs:
            self.previous[sig] = signal.signal(sig, self._stop)

    def _stop(self, signum, frame) -> None:
        name = signal.Signals(signum).name
        if self.stopping:
            self.deferred.append(name)
            return
        self.stopping = True
        if self.agree:
            self.requested = name
            return
        raise KeyboardInterrupt(name)

    @contextmanager
    def saving(self):
        """Defer stop signals while the block runs (a last checkpoint's save)."""
        stopping, self.stopping = self.stopping, True
        try:
            yield
        finally:
            self.stopping = stopping

    def note(self) -> str:
        """A message tail naming the deferred signals ('' for none)."""
        if not self.deferred:
            return ""
        return f"; {', '.join(self.deferred)} during the save deferred"

    def restore(self) -> None:
        for sig, h in self.previous.items():
            signal.signal(sig, h)
        self.previous = {}


class Progress:
    """A tqdm bar over simulated time [s] with step, dt, steps/s and solver iterations."""

    def __init__(self, t: float, t_end: float, step0: int):
        self.step0 = step0
        if math.isfinite(t_end):
            total, fmt = (
                t_end,
                "{l_bar}{bar}| {n:.4g}/{total:.4g} s [{elapsed}<{remaining}{postfix}]",
            )
        else:  # n_steps only: no end time to show
            total, fmt = None, "{n:.4g} s [{elapsed}{postfix}]"
        self.bar = tqdm(total=total, initial=t, unit="s(sim)", dynamic_ncols=True, bar_format=fmt)

    def show(self, t: float, step: int, dt: float, stats: dict | None, seconds: float) -> None:
        post = f"step {step}, dt {dt:.3g} s, {(step - self.step0) / max(seconds, 1e-9):.1f} steps/s"
        if stats and "iterations" in stats:
            post += f", {stats['iterations']} its"
        self.bar.set_postfix_str(post, refresh=False)
        self.bar.update(t - self.bar.n)  # to simulated time t

    def close(self) -> None:
        self.bar.close()


def save(path, payload: dict | None) -> Path:
    """Save a checkpoint payload; None (distributed, not rank 0) saves nothing."""
    return Path(path) if payload is None else save_checkpoint(path, payload)


class RunLoop:
    """One call of :meth:`Simulation.run <torchsph.run.simulation.Simulation.run>`: the
    current state and step count (``state`` is only ever the last completed step), the
    schedule, the last checked state and what a checkpoint of it needs."""

    def __init__(
        self,
        sim,
        *,
        writer,
        t_end: float,
        n_max: float,
        every: float,
        checkpoint_path,
        checkpoint_every: float,
        check_every: int,
        step0: int,
        schedule: Schedule,
    ):
        self.sim, self.writer = sim, writer
        self.t_end, self.n_max = t_end, n_max
        self.every, self.checkpoint_every = every, checkpoint_every
        self.checkpoint_path, self.check_every = checkpoint_path, check_every
        self.step0 = self.step = step0
        self.schedule = schedule
        self.probing = writer is not None and sim.probes is not None
        self.eps = 1e-12 * max(1.0, abs(t_end) if math.isfinite(t_end) else 1.0)
        self.state = self.last_good = self.good = self.bar = None
        self.t_begin = self.t0 = 0.0
        self.signals = StopSignals(agree=sim.domain is not None)
        self.agreed = False  # distributed: every rank stops at this step (a signal somewhere)
        self.dt_first = self.dt_stable = 0.0  # [s] the stable dt: the run's first, the latest
        self.saved: tuple[int, float] | None = None  # (step, t) of this call's last checkpoint
        self.stale: tuple[Path, float] | None = None  # an earlier interrupted checkpoint, its t

    def run(self, state, *, progress: bool):
        """(final state, RunInfo)."""
        sim = self.sim
        self.state = state
        builds0 = sim.neighbours.n_builds
        self.bar = Progress(state.t, self.t_end, self.step0) if progress else None
        self._start()
        self.last_good, self.t_begin = self.state, self.state.t
        self.t0 = time.perf_counter()
        self.good = sim.snapshot(self.step0, self.schedule.as_dict())
        if self.checkpoint_path is not None:
            stop = Path(self.checkpoint_path).with_suffix(".interrupted.pt")
            t_stop = checkpoint_time(stop)
            self.stale = None if t_stop is None else (stop, t_stop)
        self.signals.install()
        try:
            while self.state.t < self.t_end - self.eps and self.step < self.n_max:
                self._iterate()
                if sim.scheme.finished:  # e.g. a steady state reached
                    break
            # the last steps since the last check: particles that left are removed, as in it
            self.state = sim.remove_lost(self.state, self.step)
            sim.check(self.state, self.step)
        except KeyboardInterrupt as exc:
            raise self._interrupted(exc) from None
        except Exception as exc:
            err = self._failed(exc)
            if err is None:
                raise
            raise err from exc
        finally:
            with self.signals.saving():  # the last /segments row too
                if self.bar is not None:
                    self.bar.close()
                self._segment()
            self.signals.restore()
        return self.state, self._finish(builds0)

    # ---------------------------------------------------------------- one iteration
    def _start(self) -> None:
        """The first frame of a new file and the first probe sample; a warning for a fixed
        dt above ``WARN_DT_FACTOR`` x the scheme's stability limit."""
        w, state = self.writer, self.state
        dts = self.sim.dt_limit(state)
        if dts is not None and dts[0] > WARN_DT_FACTOR * dts[1]:
            warnings.warn(f"{_dt_excess(*dts)}; the run may blow up", stacklevel=4)
        if w is not None and w.n_frames == 0:
            w.write_frame(state, extra_fields=frame_extras(state, w))
        if self.probing and state.t >= self.schedule.next_probe - 1e-15:
            w.write_series("probes", self.sim.probes.sample(state))
            next_probe = state.t + self.sim.policy.probe_every
            self.schedule = replace(self.schedule, next_probe=next_probe)

    def _iterate(self) -> None:
        sim, w, eps = self.sim, self.writer, self.eps
        if sim.policy.spray_speed > 0:
            self.state = sim.remove_spray(self.state, self.step)
        dt, stop = sim.agreed_dt(self.state, stop=self.signals.requested is not None)
        if stop:  # a signal on some rank: all stop here, at the last completed step
            self.agreed = True
            raise KeyboardInterrupt(self.signals.requested or "a signal to another rank")
        self.dt_stable = dt
        self.dt_first = self.dt_first or dt
        if math.isfinite(self.t_end):
            dt = min(dt, self.t_end - self.state.t)
        self.state = sim.advance(self.state, dt, self.step)
        self.step += 1
        if self.probing and self.state.t >= self.schedule.next_probe - eps:
            self._probe()
        solve = sim.scheme.last_solve  # implicit schemes' solves
        stats = solve.stats if solve else None
        if w is not None and stats:  # numeric columns (not e.g. the method name)
            w.write_series("solver", {"t": self.state.t, "step": self.step, **solve.columns()})
        checked = bool(self.check_every) and self.step % self.check_every == 0
        if checked:
            self._check()
        if w is not None and self.state.t >= self.schedule.next_frame - eps:
            self._check()
            checked = True
            self._frame(dt)
        if self.checkpoint_path is not None and self.state.t >= self.schedule.next_checkpoint - eps:
            self._checkpoint()
        if checked:  # after this step's frame and checkpoint moved the schedule on
            self.last_good = self.state
            self.good = sim.snapshot(self.step, self.schedule.as_dict())
        if self.bar is not None:
            el = time.perf_counter() - self.t0
            self.bar.show(self.state.t, self.step, dt, stats, el)

    def _probe(self) -> None:
        t, every = self.state.t, self.sim.policy.probe_every
        self.writer.write_series("probes", self.sim.probes.sample(self.state))
        nxt = past(self.schedule.next_probe, t, every, self.eps) if every > 0 else t
        self.schedule = replace(self.schedule, next_probe=nxt)

    def _check(self) -> None:
        """Remove lost particles, check the state (non-finite, outside, too fast) and the
        stable dt against its first value (a host float: no further sync)."""
        self.state = self.sim.remove_lost(self.state, self.step)
        self.sim.check(self.state, self.step)
        frac = self.sim.policy.min_dt_fraction
        if frac > 0 and self.dt_stable < frac * self.dt_first:
            raise SimulationError(
                f"dt collapse at step {self.step}, t = {self.state.t:.6g} s: the stable dt "
                f"{self.dt_stable:.3g} s is below runtime.min_dt_fraction x the first dt = "
                f"{frac:g} x {self.dt_first:.3g} s: the run diverges "
                "(runtime.min_dt_fraction=0 turns the guard off)"
            )

    def _frame(self, dt: float) -> None:
        w, state = self.writer, self.state
        w.write_frame(state, extra_fields=frame_extras(state, w))
        w.write_series("diagnostics", self.sim.diagnostics(state, step=self.step, dt=dt))
        nxt = past(self.schedule.next_frame, state.t, self.every, self.eps)
        self.schedule = replace(self.schedule, next_frame=nxt)

    def _checkpoint(self) -> None:
        """Move the checkpoint time on first: the checkpoint holds the schedule after it."""
        nxt = past(self.schedule.next_checkpoint, self.state.t, self.checkpoint_every, self.eps)
        self.schedule = replace(self.schedule, next_checkpoint=nxt)
        self._save_regular()
        self.saved = (self.step, self.state.t)

    def _save_regular(self) -> Path:
        """Save ``checkpoint.pt`` (rank 0's gathered state when distributed); one at or past
        the time of an earlier ``.interrupted.pt`` in its folder removes that stale file."""
        payload = self._payload()
        path = save(self.checkpoint_path, payload)
        if payload is not None and self.stale and self.state.t >= self.stale[1] - self.eps:
            self.stale[0].unlink(missing_ok=True)
            LOG.info(
                "removed %s (t = %.6g s): passed by %s at t = %.6g s",
                self.stale[0],
                self.stale[1],
                path.name,
                self.state.t,
            )
            self.stale = None
        return path

    def _payload(self) -> dict | None:
        return self.sim.checkpoint_payload(
            self.state, step=self.step, schedule=self.schedule.as_dict()
        )

    # ---------------------------------------------------------------- the end
    def _interrupted(self, exc: KeyboardInterrupt) -> RunInterrupted:
        why = f" ({exc.args[0]})" if exc.args else ""
        msg = f"interrupted{why} at step {self.step}, t = {self.state.t:.6g} s"
        if self.checkpoint_path is not None and (self.sim.domain is None or self.agreed):
            stop = Path(self.checkpoint_path).with_suffix(".interrupted.pt")
            saved = self._save_last(stop, self._payload())  # distributed: gathered on rank 0
            if saved.startswith("last good"):
                saved = f"state saved to {stop} (restart={stop} continues)"
            msg += f"; {saved}"
        return RunInterrupted(msg + self.signals.note())

    def _failed(self, exc: Exception) -> SimulationError | None:
        """The error to raise (None: re-raise ``exc``), after saving the last checked state
        with its step count, schedule, list reference, counters and scheme scalars."""
        sim = self.sim
        if self.checkpoint_path is not None:
            fail = Path(self.checkpoint_path).with_suffix(".failed.pt")
            if sim.domain is not None:  # no collectives on the failure path
                fail = fail.with_suffix(f".rank{sim.domain.rank}.pt")
                pl = sim.checkpoint_payload(self.last_good, snapshot=self.good, gather=False)
                pl["part"] = {"rank": sim.domain.rank, "world": sim.domain.world}  # not whole
            else:
                pl = sim.checkpoint_payload(self.last_good, snapshot=self.good)
            saved = self._save_last(fail, pl)
            return SimulationError(f"{self._diagnosed(self._located(exc))}\n{saved}")
        if isinstance(exc, SimulationError) and self._diagnosed("") == "":
            return None
        return SimulationError(
            self._diagnosed(f"step {self.step}, t = {self.state.t:.6g} s: {exc}")
        )

    def _diagnosed(self, msg: str) -> str:
        """``msg`` led by the cause when the scheme's fixed dt is above its stability limit
        at the last good state (the spray / lost-particle advice then dropped: the symptom)."""
        try:
            dts = self.sim.dt_limit(self.last_good)
        except Exception:  # noqa: BLE001 - the diagnosis must not hide the failure
            dts = None
        if dts is None or dts[0] <= dts[1]:
            return msg
        msg = re.sub(r"; raise neighbours\.spray_speed or max_lost$", "", msg)
        return f"{_dt_excess(*dts)} (at the last good state, step {self.good['step']}): " + (
            f"the likely cause of\n{msg}" if msg else ""
        )

    def _save_last(self, path: Path, payload: dict) -> str:
        """Save a last checkpoint (signals deferred); the sentence that says where it is or,
        on a full disk, that it is not and which earlier checkpoint is intact."""
        try:
            with self.signals.saving():
                if payload is not None:  # None: distributed, not rank 0
                    save_checkpoint(path, payload)
        except DiskFullError as err:
            ck = Path(self.checkpoint_path)
            at = f" (step {self.saved[0]}, t = {self.saved[1]:.6g} s)" if self.saved else ""
            last = (
                f"the last checkpoint {ck}{at} is intact" if ck.is_file() else "no checkpoint yet"
            )
            return f"{path.name} not saved: {err}; {last}"
        return f"last good state saved to {path}"

    def _located(self, exc: Exception) -> str:
        """``exc``'s message, led by the failing step and its start time unless it names a
        step already (solver failures, e.g. a Poisson solve not converged, do not)."""
        msg = str(exc)
        if re.search(r"\bstep \d+", msg):
            return msg
        return f"step {self.step + 1}, t = {self.state.t:.6g} s: {type(exc).__name__}: {msg}"

    def _segment(self) -> None:
        """This process's share of the run in ``/segments`` (kept across restarts)."""
        if self.writer is None:
            return
        self.writer.write_series(
            "segments",
            {
                "t_start": self.t_begin,
                "t_stop": self.state.t,
                "step_start": self.step0,
                "step_stop": self.step,
                "seconds": time.perf_counter() - self.t0,
                "threads": torch.get_num_threads(),
                "ranks": 1 if self.sim.domain is None else self.sim.domain.world,
            },
        )

    def _finish(self, builds0: int) -> RunInfo:
        """The last frame (unless written at this time) and checkpoint; the RunInfo."""
        sim, w, state = self.sim, self.writer, self.state
        if w is not None and (w.n_frames == 0 or w.times[-1] < state.t - self.eps):
            w.write_frame(state, extra_fields=frame_extras(state, w))
            w.write_series("diagnostics", sim.diagnostics(state, step=self.step, dt=0.0))
        ck = None
        if self.checkpoint_path is not None:
            ck = self._save_regular()
        return RunInfo(
            steps=self.step - self.step0,
            seconds=time.perf_counter() - self.t0,
            neighbour_builds=sim.neighbours.n_builds - builds0,
            t=state.t,
            checkpoint=ck,
            total_steps=self.step,
        )


def run(
    sim,
    state,
    *,
    t_end: float | None = None,
    n_steps: int | None = None,
    writer=None,
    every: float = 0.0,
    checkpoint_path: Path | None = None,
    checkpoint_every: float = 0.0,
    progress: bool = False,
    check_every: int = 20,
    step0: int = 0,
    schedule: dict | None = None,
):
    """Advance ``state`` with ``sim`` to ``t_end`` [s] (or ``n_steps`` steps; neither: the
    scene's ``t_end``): :meth:`Simulation.run <torchsph.run.simulation.Simulation.run>`."""
    if t_end is None and n_steps is None:
        t_end = sim.scene.t_end
    t_end = math.inf if t_end is None else float(t_end)
    n_max = math.inf if n_steps is None else int(step0 + n_steps)
    loop = RunLoop(
        sim,
        writer=writer,
        t_end=t_end,
        n_max=n_max,
        every=every,
        checkpoint_path=checkpoint_path,
        checkpoint_every=checkpoint_every,
        check_every=check_every,
        step0=step0,
        schedule=Schedule.start(state.t, schedule, every=every, checkpoint_every=checkpoint_every),
    )
    return loop.run(state, progress=progress)
