"""The simulation: a ``torch.nn.Module`` that steps a particle state, and the run loop.

``Simulation.from_config(cfg)`` is where the Hydra/OmegaConf config stops: everything below
takes keyword arguments.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from .config.validate import validate
from .errors import ConfigError, RunInterrupted, SimulationError
from .kernels import make_kernel
from .neighbours import NeighbourSearch
from .operators import Neighbourhood
from .scenes import Scene, build_scene
from .state import FLUID, ParticleState

DTYPES = {"float32": torch.float32, "float64": torch.float64}


def make_scheme(
    name: str, *, neighbours: Neighbourhood, scene: Scene, solver: dict | None = None, **kw
) -> nn.Module:
    """Build scheme ``name`` for ``scene`` from its validated config keys (minus ``name``)."""
    from .schemes import scheme_module

    return scheme_module(name).from_config(kw, neighbours=neighbours, scene=scene, solver=solver)


def _search(scene: Scene, kernel, nb_cfg: dict) -> NeighbourSearch:
    return NeighbourSearch(
        support=kernel.support,
        lo=scene.lo,
        hi=scene.hi,
        periodic=scene.periodic,
        skin=nb_cfg["skin"] * kernel.support,
        max_candidates=nb_cfg["max_candidates"],
        open_hi=scene.open_hi,
        clamp_outside=nb_cfg["out_of_domain"] == "remove",
    )


@dataclass
class RunInfo:
    """What a run did: steps, wall time, neighbour builds, final time, output paths."""

    steps: int
    seconds: float
    neighbour_builds: int
    t: float
    output: Path | None = None
    checkpoint: Path | None = None


class Simulation(nn.Module):
    """Steps a :class:`ParticleState` with a scheme; holds constants, never particle data.

    Args:
        scene: the set-up (geometry, materials, physics flags, initial state).
        scheme: a scheme module with ``step(state, dt)`` and ``stable_dt(state)``.
        neighbours: the neighbour-list life cycle shared with the scheme.
    """

    def __init__(self, *, scene: Scene, scheme: nn.Module, neighbours: Neighbourhood, domain=None):
        super().__init__()
        self.scene = scene
        self.scheme = scheme
        self.neighbours = neighbours
        # distributed runs: a torchsph.distributed.Domain (None = one process, a strict no-op)
        self.domain = domain
        if domain is not None:
            domain.attach(neighbours)

    # ---------------------------------------------------------------- construction
    @classmethod
    def from_config(cls, cfg) -> Simulation:
        """Build from a composed config (OmegaConf or nested dict); validates it first."""
        c = validate(cfg)
        dtype = DTYPES[c["runtime"]["dtype"]]
        device = torch.device(c["runtime"]["device"])
        sc = dict(c["scene"])
        name = sc.pop("name")
        h = c["kernel"]["h_factor"] * sc["dx"]
        dim = sc.get("dim", 2)
        kernel = make_kernel(c["kernel"]["name"], dim, h)
        scene = build_scene(name, support=kernel.support, device=device, dtype=dtype, **sc)
        nb_cfg = c["neighbours"]
        try:
            search = _search(scene, kernel, nb_cfg)
        except ValueError as exc:  # geometry the grid cannot hold: a configuration problem
            raise ConfigError(
                f"scene.dx = {c['scene']['dx']} with kernel.h_factor = "
                f"{c['kernel']['h_factor']}: {exc}"
            ) from None
        neighbours = Neighbourhood(search, kernel, sort=nb_cfg["sort"])
        sk = dict(c["scheme"])
        scheme = make_scheme(
            sk.pop("name"), neighbours=neighbours, scene=scene, solver=c.get("solver"), **sk
        )
        from .distributed.domain import make_domain

        # None unless torch.distributed runs with > 1 rank
        contract = scheme.contract
        domain = make_domain(
            search,
            support=kernel.support,
            depth=contract.halo_depth,
            sync_updates=contract.distributed == "halo",
        )
        if domain is not None and contract.distributed == "collective":
            scheme.bind_domain(domain)  # it exchanges halos inside its solves itself
        sim = cls(scene=scene, scheme=scheme, neighbours=neighbours, domain=domain)
        sim.out_of_domain, sim.max_lost = nb_cfg["out_of_domain"], nb_cfg["max_lost"]
        spray = nb_cfg["spray_speed"]
        sim.spray_speed = (scene.spray if spray is None else spray) * scene.u_ref
        sim.spray_neighbours = nb_cfg["spray_neighbours"]
        rt = c["runtime"]
        sim.on_failure = rt["on_failure"]
        sim.max_retries, sim.retry_factor = rt["max_retries"], rt["retry_factor"]
        if scene.info.get("probes"):
            from .probes import Probes

            sim.probes = Probes(
                scene.info["probes"], kernel=kernel, dx=scene.dx, device=device, dtype=dtype
            )
            sim.probe_every = c["output"]["probe_every"]
            if domain is not None:  # interpolate over all ranks' particles (on rank 0)
                from .distributed.output import GatheredProbes

                sim.probes = GatheredProbes(domain, sim.probes)
        sim.config = c
        return sim

    def initial_state(self) -> ParticleState:
        """The scene's initial state (a fresh copy; this rank's part when distributed)."""
        state = self.scene.state.permute(
            torch.arange(self.scene.state.n, device=self.scene.state.device)
        )
        return state if self.domain is None else self.domain.distribute(state)

    # ---------------------------------------------------------------- stepping
    def forward(self, state: ParticleState, dt: float) -> ParticleState:
        """Advance one step of dt [s]."""
        if self.domain is None:
            return self.scheme.step(state, dt)
        d = self.domain
        contract = self.scheme.contract
        if any(f not in state.extra for f in contract.start_fields):  # e.g. the first rates
            state = d.strip(self.scheme.initialise(d.exchange(state)))
        local = d.exchange(state)
        if local.n == 0:  # nothing here (yet): keep time with the other ranks
            if contract.distributed == "collective":
                raise SimulationError(
                    f"rank {d.rank} of {d.world} holds no particles: {contract.name} solves "
                    "need every rank; run on fewer ranks"
                )
            return d.strip(local.replace(t=local.t + dt))
        return d.strip(self.scheme.step(local, dt))

    def stable_dt(self, state: ParticleState) -> float:
        if self.domain is None:
            return self.scheme.stable_dt(state)
        return self.domain.min(self.scheme.stable_dt(state) if state.n else math.inf)

    # fluid particles that left the domain: "remove" them (counted; DualSPHysics calls them
    # excluded particles) up to a fraction max_lost of the fluid, or stop the run ("error")
    out_of_domain = "error"
    max_lost = 0.0
    n_lost = 0
    # spray: isolated fluid particles faster than spray_speed [m/s] are removed too (counted
    # in n_lost and n_spray); "isolated": fewer pairs than spray_neighbours x the bulk median
    spray_speed = 0.0
    spray_neighbours = 0.15
    n_spray = 0
    _bulk_pairs = None
    probes = None  # torchsph.probes.Probes from the scene (recorded in /probes)
    probe_every = 0.0

    # failure policy of the run loop: "stop" or "retry" a failed step with a smaller dt
    on_failure = "stop"
    max_retries = 3
    retry_factor = 0.5
    n_retries = 0

    def _step_with_policy(self, state: ParticleState, dt: float, step: int) -> ParticleState:
        """One step; under ``on_failure = retry`` a step that raises (solver divergence,
        non-convergence with raise_on_fail, overflow) or returns non-finite fields is retried
        from the same state with dt x ``retry_factor``, up to ``max_retries`` times."""
        if self.on_failure != "retry":
            return self.forward(state, dt)
        for attempt in range(self.max_retries + 1):
            try:
                new = self.forward(state, dt)
                ok = bool(
                    torch.isfinite(new.x).all()
                    & torch.isfinite(new.v).all()
                    & torch.isfinite(new.p).all()
                )
                if ok:
                    return new
                why = "non-finite fields"
            except (RuntimeError, FloatingPointError, ValueError) as exc:
                if attempt == self.max_retries:
                    raise
                why = f"{type(exc).__name__}: {str(exc).splitlines()[0][:120]}"
            if attempt == self.max_retries:
                break
            import warnings

            self.n_retries += 1
            self.neighbours.nl = None  # the failed step may have rebuilt/reordered the list
            warnings.warn(
                f"step {step + 1}, t = {state.t:.6g} s: {why}; retrying with dt = "
                f"{dt * self.retry_factor:.3g} s (attempt {attempt + 1}/{self.max_retries})",
                stacklevel=2,
            )
            dt *= self.retry_factor
        raise SimulationError(
            f"step {step + 1}, t = {state.t:.6g} s: still failing after {self.max_retries} "
            f"retries with dt down to {dt:.3g} s ({why})"
        )

    def remove_lost(self, state: ParticleState, step: int) -> ParticleState:
        """Drop fluid particles outside the domain (policy ``out_of_domain = remove``).

        Wall particles outside, or more than ``max_lost`` of the fluid lost, stop the run.
        The neighbour list is rebuilt at the next update.
        """
        if self.out_of_domain != "remove":
            return state
        out = self.neighbours.search.overflow(state.x)
        if not bool(out.any()):
            return state
        fluid = state.kind == FLUID
        if bool((out & ~fluid).any()):
            return state  # check() reports it
        lost = int(out.sum())
        if not self._within_lost_budget(state, lost):
            return state  # check() reports it
        self.n_lost += lost
        import warnings

        warnings.warn(
            f"step {step}, t = {state.t:.6g} s: removed {lost} fluid particle(s) that left the "
            f"domain (ids {state.id[out][:5].tolist()}); {self.n_lost} removed in all",
            stacklevel=2,
        )
        self.neighbours.nl = None  # rebuild for the new particle set
        return state.select(~out)

    def _within_lost_budget(self, state: ParticleState, n: int) -> bool:
        """Whether removing n more fluid particles keeps the total within ``max_lost``."""
        n_fluid = int((state.kind == FLUID).sum()) + self.n_lost
        return self.n_lost + n <= self.max_lost * n_fluid

    def remove_spray(self, state: ParticleState, step: int) -> ParticleState:
        """Drop spray: fluid particles with fewer neighbour pairs than ``spray_neighbours``
        times the bulk's median count (fixed at the first call) and a speed above
        ``spray_speed``. In a single-phase model a droplet thrown off an impact keeps
        10-20 m/s (no air drag) and would set the CFL step of the whole run, and its re-entry
        through the Dirichlet surface layer kicks the interior; the removed particles count
        towards ``max_lost``. One host sync per step; serial runs only (the count needs the
        list's rows to be the state's particles)."""
        nl = self.neighbours.nl
        if self.spray_speed <= 0 or nl is None or nl.n != state.n or self.domain is not None:
            return state
        isolated = nl.cache.get("isolated")  # fluid rows with few pairs: fixed per list
        if isolated is None:
            fluid = state.kind == FLUID
            count = nl.row_ptr[1:] - nl.row_ptr[:-1]
            if self._bulk_pairs is None:
                self._bulk_pairs = (
                    float(count[fluid].double().median()) if bool(fluid.any()) else 0.0
                )
            isolated = fluid & (count < self.spray_neighbours * self._bulk_pairs)
            nl.cache["isolated"] = isolated
        spray = isolated & ((state.v * state.v).sum(-1) > self.spray_speed**2)
        if not bool(spray.any()):
            return state
        n = int(spray.sum())
        if not self._within_lost_budget(state, n):
            n_fluid = int((state.kind == FLUID).sum()) + self.n_lost
            raise SimulationError(
                f"step {step}, t = {state.t:.6g} s: removing {n} spray particle(s) would lose "
                f"{self.n_lost + n} of {n_fluid} fluid particles, more than neighbours.max_lost = "
                f"{self.max_lost}; raise neighbours.spray_speed or max_lost"
            )
        self.n_lost += n
        self.n_spray += n
        self.neighbours.nl = None  # rebuild for the new particle set
        return state.select(~spray)

    def check(self, state: ParticleState, step: int) -> None:
        """Raise SimulationError naming the field, step, time and first particle ids on
        non-finite values or particles outside the domain."""
        for name in ("x", "v", "p", "rho"):
            t = getattr(state, name)
            bad = ~torch.isfinite(t)
            if bad.dim() > 1:
                bad = bad.any(-1)
            if bool(bad.any()):
                ids = state.id[bad][:5].tolist()
                raise SimulationError(
                    f"non-finite {name} at step {step}, t = {state.t:.6g} s, particle ids {ids}"
                )
        out = self.neighbours.search.overflow(state.x)
        if bool(out.any()):
            ids = state.id[out][:5].tolist()
            raise SimulationError(
                f"{int(out.sum())} particle(s) left the domain {self.scene.lo} .. {self.scene.hi} "
                f"at step {step}, t = {state.t:.6g} s; first ids {ids}"
            )

    def run(
        self,
        state: ParticleState,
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
    ) -> tuple[ParticleState, RunInfo]:
        """Advance to ``t_end`` [s] (or ``n_steps`` steps), writing frames every ``every`` s
        and checkpoints every ``checkpoint_every`` s. Returns (state, RunInfo).

        On failure (SimulationError, solver error, overflow) the last good state is written as
        a checkpoint (``checkpoint_path`` with suffix ``.failed.pt``) before re-raising.
        """
        from .io.checkpoint import save_checkpoint

        if t_end is None and n_steps is None:
            t_end = self.scene.t_end
        t_end = math.inf if t_end is None else float(t_end)
        n_max = math.inf if n_steps is None else int(step0 + n_steps)
        sched = dict(schedule or {})
        next_frame = sched.get("next_frame", state.t + every if every > 0 else math.inf)
        next_ckpt = sched.get(
            "next_checkpoint", state.t + checkpoint_every if checkpoint_every > 0 else math.inf
        )
        step = step0
        builds0 = self.neighbours.n_builds
        bar = None
        if progress:
            from tqdm import tqdm

            total = t_end if math.isfinite(t_end) else None
            bar = tqdm(
                total=total,
                initial=state.t,
                unit="s(sim)",
                dynamic_ncols=True,
                bar_format="{l_bar}{bar}| {n:.4g}/{total:.4g} s [{elapsed}<{remaining}{postfix}]",
            )
        if writer is not None and writer.n_frames == 0:
            writer.write_frame(state, extra_fields=self._frame_extras(state, writer))
        probing = writer is not None and self.probes is not None
        next_probe = sched.get("next_probe", state.t)
        if probing and state.t >= next_probe - 1e-15:
            writer.write_series("probes", self.probes.sample(state))
            next_probe = state.t + self.probe_every
        last_good = state
        t_begin = state.t
        t0 = time.perf_counter()
        eps = 1e-12 * max(1.0, abs(t_end) if math.isfinite(t_end) else 1.0)

        def _save(path, pl):  # distributed: rank 0 holds the gathered payload
            return Path(path) if pl is None else save_checkpoint(path, pl)

        def _schedule():
            return {
                "next_frame": next_frame,
                "next_checkpoint": next_ckpt,
                "next_probe": next_probe,
            }

        def payload(s, st):
            return self.checkpoint_payload(s, step=st, schedule=_schedule())

        good = self._snapshot(step0, _schedule())  # what a checkpoint of last_good needs

        # SIGTERM (schedulers, kill) and an inherited-ignored SIGINT (a run started in the
        # background) stop the run like Ctrl-C: the last completed step is saved
        handlers = {}
        if threading.current_thread() is threading.main_thread():

            def _stop(signum, frame):
                raise KeyboardInterrupt(signal.Signals(signum).name)

            sigs = [signal.SIGTERM]
            if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
                sigs.append(signal.SIGINT)
            for sig in sigs:
                handlers[sig] = signal.signal(sig, _stop)
        try:
            while state.t < t_end - eps and step < n_max:
                if self.spray_speed > 0:
                    state = self.remove_spray(state, step)
                dt = self.stable_dt(state)
                if math.isfinite(t_end):
                    dt = min(dt, t_end - state.t)
                state = self._step_with_policy(state, dt, step)
                step += 1
                if probing and state.t >= next_probe - eps:
                    writer.write_series("probes", self.probes.sample(state))
                    if self.probe_every > 0:
                        while next_probe <= state.t + eps:
                            next_probe += self.probe_every
                    else:  # every step
                        next_probe = state.t
                solve = self.scheme.last_solve  # implicit schemes' solves
                stats = solve.stats if solve else None
                if writer is not None and stats:  # numeric columns (not e.g. the method name)
                    writer.write_series("solver", {"t": state.t, "step": step, **solve.columns()})
                checked = bool(check_every) and step % check_every == 0
                if checked:
                    state = self.remove_lost(state, step)
                    self.check(state, step)
                if writer is not None and state.t >= next_frame - eps:
                    state = self.remove_lost(state, step)
                    self.check(state, step)
                    checked = True
                    writer.write_frame(state, extra_fields=self._frame_extras(state, writer))
                    writer.write_series("diagnostics", self.diagnostics(state, step=step, dt=dt))
                    while next_frame <= state.t + eps:
                        next_frame += every
                if checkpoint_path is not None and state.t >= next_ckpt - eps:
                    while next_ckpt <= state.t + eps:
                        next_ckpt += checkpoint_every
                    _save(checkpoint_path, payload(state, step))
                if checked:  # after this step's frame and checkpoint moved the schedule on
                    last_good, good = state, self._snapshot(step, _schedule())
                if bar is not None:
                    el = time.perf_counter() - t0
                    bar.n = state.t
                    post = (
                        f"step {step}, dt {dt:.3g} s, {(step - step0) / max(el, 1e-9):.1f} steps/s"
                    )
                    if stats and "iterations" in stats:
                        post += f", {stats['iterations']} its"
                    bar.set_postfix_str(post, refresh=False)
                    bar.update(0)
            self.check(state, step)
        except KeyboardInterrupt as exc:
            # ``state`` is the last completed step (assigned only after a step returns)
            why = f" ({exc.args[0]})" if exc.args else ""
            msg = f"interrupted{why} at step {step}, t = {state.t:.6g} s"
            if checkpoint_path is not None and self.domain is None:
                stop = Path(checkpoint_path).with_suffix(".interrupted.pt")
                save_checkpoint(stop, payload(state, step))
                msg += f"; state saved to {stop} (restart={stop} continues)"
            raise RunInterrupted(msg) from None
        except Exception as exc:
            if checkpoint_path is not None:
                fail = Path(checkpoint_path).with_suffix(".failed.pt")
                if self.domain is not None:  # no collectives on the failure path
                    fail = fail.with_suffix(f".rank{self.domain.rank}.pt")
                    pl = self.checkpoint_payload(last_good, snapshot=good, gather=False)
                    save_checkpoint(fail, pl)
                else:
                    # with that state's step count, output schedule, list reference, removal
                    # counters and scheme scalars: a restart continues from it exactly
                    save_checkpoint(fail, self.checkpoint_payload(last_good, snapshot=good))
                raise SimulationError(f"{exc}\nlast good state saved to {fail}") from exc
            if isinstance(exc, SimulationError):
                raise
            raise SimulationError(f"step {step}, t = {state.t:.6g} s: {exc}") from exc
        finally:
            for sig, h in handlers.items():
                signal.signal(sig, h)
            if bar is not None:
                bar.close()
            if writer is not None:  # this process's share of the run (kept across restarts)
                writer.write_series(
                    "segments",
                    {
                        "t_start": t_begin,
                        "t_stop": state.t,
                        "step_start": step0,
                        "step_stop": step,
                        "seconds": time.perf_counter() - t0,
                        "threads": torch.get_num_threads(),
                        "ranks": 1 if self.domain is None else self.domain.world,
                    },
                )
        if writer is not None and (writer.n_frames == 0 or writer.times[-1] < state.t - eps):
            writer.write_frame(state, extra_fields=self._frame_extras(state, writer))
            writer.write_series("diagnostics", self.diagnostics(state, step=step, dt=0.0))
        ck = None
        if checkpoint_path is not None:
            ck = _save(checkpoint_path, payload(state, step))
        info = RunInfo(
            steps=step - step0,
            seconds=time.perf_counter() - t0,
            neighbour_builds=self.neighbours.n_builds - builds0,
            t=state.t,
            checkpoint=ck,
        )
        info.total_steps = step
        return state, info

    # ---------------------------------------------------------------- diagnostics & restart
    def diagnostics(self, state: ParticleState, *, step: int, dt: float) -> dict:
        """Kinetic energy [J (per m in 2D)], fluid mass [kg], max speed [m/s] (host values)."""
        f = state.kind == FLUID
        m = state.m[f]
        v2 = (state.v[f] ** 2).sum(-1)
        vals = torch.stack(
            [0.5 * (m * v2).sum(), m.sum(), v2.max().sqrt() if v2.numel() else m.sum() * 0]
        )
        if self.domain is not None:  # global sums and maximum
            vals = torch.cat(
                [self.domain.allreduce(vals[:2], "sum"), self.domain.allreduce(vals[2:], "max")]
            )
        ke, mass, vmax = vals.tolist()
        return {
            "t": state.t,
            "step": step,
            "dt": dt,
            "kinetic_energy": ke,
            "mass": mass,
            "max_speed": vmax,
            "n_lost": self.n_lost,
            "n_spray": self.n_spray,
        }

    def _frame_extras(self, state, writer):
        fields = getattr(writer, "requested_extra", None) or ()
        out = {}
        if "speed" in fields:
            out["speed"] = torch.linalg.vector_norm(state.v, dim=-1)
        if "m" in fields:
            out["m"] = state.m
        return out or None

    def _snapshot(self, step: int, schedule: dict) -> dict:
        """Everything of a checkpoint but the state, as of now: step count, output schedule,
        the neighbour list's reference positions, removal counters, the scheme's scalars."""
        nl = self.neighbours.nl
        return {
            "step": step,
            "schedule": schedule,
            "x_ref": None if nl is None else nl.x_ref,
            "counters": {"n_lost": self.n_lost, "n_spray": self.n_spray, "bulk": self._bulk_pairs},
            "scheme": self.scheme.checkpoint_state(),
        }

    def checkpoint_payload(
        self,
        state: ParticleState,
        *,
        step: int | None = None,
        schedule: dict | None = None,
        gather: bool = True,
        snapshot: dict | None = None,
    ) -> dict | None:
        """What a restart needs: the state, its step count and output schedule, the
        neighbour list's reference positions, the removal counters and the scheme's scalars.
        ``snapshot`` (step, schedule, x_ref, counters, scheme) gives them for an earlier state
        than the current one (the failure checkpoint's last good state)."""
        from .io.checkpoint import state_to_dict

        snap = snapshot or self._snapshot(step, schedule or {})
        x_ref = snap["x_ref"]
        if self.domain is not None:  # all ranks' particles by global id, on rank 0
            state, x_ref = (self.domain.gather(state) if gather else state), None
            if state is None:
                return None
        return {
            "state": state_to_dict(state),
            "step": int(snap["step"]),
            "x_ref": x_ref,
            "schedule": {k: float(v) for k, v in snap["schedule"].items()},
            "config": getattr(self, "config", None) and _yaml(self.config),
            # scalars a scheme carries from step to step (e.g. VMS's tau reference values)
            "scheme": dict(snap["scheme"]),
            "counters": dict(snap["counters"]),
        }

    def restore(self, payload: dict, *, device=None, dtype=None) -> tuple[ParticleState, int, dict]:
        """State, step and output schedule from a checkpoint payload; the neighbour list is
        rebuilt exactly as it was, so the continuation is bit-identical."""
        from .io.checkpoint import state_from_dict

        state = state_from_dict(payload["state"], device=device)
        if dtype is not None:
            state = state.to(dtype=dtype)
        counters = payload.get("counters") or {}
        self.n_lost, self.n_spray = counters.get("n_lost", 0), counters.get("n_spray", 0)
        self._bulk_pairs = counters.get("bulk")
        self.scheme.restored(payload.get("scheme") or {})  # no start-up initialisation
        if self.domain is not None:  # any rank count: re-decompose the saved particles
            return (
                self.domain.distribute(state),
                int(payload["step"]),
                dict(payload.get("schedule") or {}),
            )
        if payload.get("x_ref") is not None:
            self.neighbours.restore(payload["x_ref"].to(device=state.device, dtype=state.dtype))
        return state, int(payload["step"]), dict(payload.get("schedule") or {})


def _yaml(c: dict) -> str:
    from omegaconf import OmegaConf

    return OmegaConf.to_yaml(OmegaConf.create(c))
