"""Command line: ``torchsph [hydra overrides]`` runs a simulation (``-m``: a sweep, every job
run, the failures counted); ``torchsph plot|animate|report RUN`` makes pictures of a run,
``validate`` compares it with an experiment, ``export`` writes its series as CSV, ``list``
names the config groups' options; ``--help`` and ``--version`` describe the app.

The run's last line on standard output is ``output: <path of the HDF5 file>``.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from .commands import catalog

VIZ_COMMANDS = ("plot", "animate", "report")
OTHER_COMMANDS = ("validate", "export", "list")


AUTO_ONE_THREAD_BELOW = 20_000  # particles; runtime.threads = 0 (auto) uses one thread below


STATE_FIELDS = ("x", "v", "p", "rho", "kind", "id", "m")  # output.fields held by the state


def _setup_runtime(rt: dict) -> None:
    """Threads, seed and, one GPU per rank, the rank's device (``rt`` is updated in place:
    the config every later step reads)."""
    import torch

    from .distributed import comm

    if rt["threads"] > 0:
        torch.set_num_threads(rt["threads"])
    torch.manual_seed(rt["seed"])
    if rt["device"] == "cuda" and comm.world_size() > 1:  # one GPU per rank
        rt["device"] = f"cuda:{comm.local_rank() % torch.cuda.device_count()}"


def _start(sim, c: dict, payload: dict | None):
    """(state, step0, schedule): the checkpoint's with ``restart``, else the scene's."""
    import torch

    from .run.restart import check_particles
    from .simulation import DTYPES

    if payload is None:
        return sim.initial_state(), 0, None
    n0 = sim.scene.state
    check_particles(payload, c["restart"], n_scene=n0.n, dim=n0.dim)
    return sim.restore(
        payload,
        device=torch.device(c["runtime"]["device"]),
        dtype=DTYPES[c["runtime"]["dtype"]],
    )


def _metadata(sim, c: dict, state) -> dict:
    """The run file's ``/`` attributes beyond the config."""
    return {
        "scene": c["scene"]["name"],
        "scheme": c["scheme"]["name"],
        "dim": state.dim,
        "dx": c["scene"]["dx"],
        "n_particles": _global_count(sim, state.n),
        **({"ranks": sim.domain.world} if sim.domain is not None else {}),
        "device": str(state.device),
        "dtype": c["runtime"]["dtype"],
        "kernel": c["kernel"]["name"],
        "h": sim.neighbours.kernel.h,
    }


def _writer(sim, c: dict, state, run_dir: Path, resolved: str, meta: dict):
    """The run's writer: rank 0's RunWriter (a new file, or the existing one resumed at a
    restart), per-rank files (``output.per_rank``), gathered to rank 0 when distributed."""
    from .distributed import comm
    from .distributed.output import GatheringWriter, RankFilesWriter
    from .errors import ConfigError
    from .io.writer import RunWriter

    out = c["output"]
    stem = out["name"] or c["scene"]["name"]
    h5 = run_dir / f"{stem}.h5"
    kw = {
        "config_yaml": resolved,
        "fields": tuple(f for f in out["fields"] if f in STATE_FIELDS),
        "derived_fields": tuple(f for f in out["fields"] if f not in STATE_FIELDS),
    }
    per_rank = out["per_rank"] and sim.domain is not None
    if per_rank and c["restart"]:
        raise ConfigError(
            "output.per_rank = true with restart = true: not supported (the rank count may "
            "change at a restart); restart with output.per_rank=false"
        )
    if per_rank:  # every rank its own file, rank 0 the assembling XDMF
        mine = run_dir / f"{stem}.rank{sim.domain.rank}.h5"
        writer = RunWriter(mine, metadata={**meta, "rank": sim.domain.rank}, **kw)
        return RankFilesWriter(sim.domain, writer, run_dir / f"{stem}.xdmf")
    if comm.rank() != 0:
        writer = None
    elif c["restart"] and h5.exists():
        writer = RunWriter.open_existing(h5, t_restart=state.t, metadata=meta, **kw)
    else:
        writer = RunWriter(h5, metadata=meta, **kw)
    if sim.domain is None:
        return writer
    return GatheringWriter(sim.domain, writer, derived_fields=kw["derived_fields"])


def _restart_config(cfg, overrides) -> tuple[dict, dict | None]:
    """(config, checkpoint payload): with ``restart``, the checkpoint's own config under the
    command line's ``overrides`` (:func:`torchsph.run.restart.restart_config`)."""
    from omegaconf import DictConfig, OmegaConf

    from .io.checkpoint import load_checkpoint
    from .run.restart import restart_config

    c = OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else dict(cfg)
    c.pop("hydra", None)
    path = c.get("restart")
    if not path or not isinstance(path, str):
        return c, None
    payload = load_checkpoint(path)
    return restart_config(c, payload, path, overrides), payload


def _refuse_finished_run(run_dir: Path, c: dict) -> None:
    """Refuse (ConfigError) a run folder holding a finished run (its ``<stem>.h5``, per-rank
    files or ``checkpoint.pt``) unless the run continues one of that folder's own checkpoints
    or ``output.overwrite`` is true."""
    from .errors import ConfigError

    stem = c["output"]["name"] or c["scene"]["name"]
    found = [run_dir / f"{stem}.h5", run_dir / "checkpoint.pt"]
    found = sorted(
        {p.name for p in found if p.exists()} | {p.name for p in run_dir.glob(f"{stem}.rank*.h5")}
    )
    r = c["restart"]
    if (
        not found
        or c["output"]["overwrite"]
        or (r and Path(r).resolve().parent == run_dir.resolve())
    ):
        return
    raise ConfigError(
        f"hydra.run.dir = {run_dir} holds a finished run ({', '.join(found)}): not overwritten; "
        f"continue it with restart={run_dir / 'checkpoint.pt'} (into the same folder), or "
        "replace it with output.overwrite=true (or pick another hydra.run.dir)"
    )


def run_from_config(cfg, run_dir: Path, overrides=None) -> Path:
    """Run the composed config, writing into ``run_dir``; returns the HDF5 path.

    ``overrides``: the command line's Hydra overrides; with ``restart`` the keys they do not
    name come from the checkpoint's config (None: ``cfg`` as given, checked against it)."""
    import torch
    from omegaconf import OmegaConf

    from .config.validate import validate
    from .distributed import comm
    from .run.restart import check_time
    from .simulation import Simulation

    c, payload = _restart_config(cfg, overrides)
    c = validate(c)
    _refuse_finished_run(run_dir, c)
    if payload is not None:
        check_time(payload, c["restart"], t_end=c["scene"]["t_end"])
    _setup_runtime(c["runtime"])
    rank0 = comm.rank() == 0  # distributed: rank 0 writes, every rank computes
    run_dir.mkdir(parents=True, exist_ok=True)
    resolved = OmegaConf.to_yaml(OmegaConf.create(c))
    if rank0:
        (run_dir / "config_resolved.yaml").write_text(resolved)
    sim = Simulation.from_config(c)
    if c["runtime"]["threads"] == 0 and sim.scene.state.n < AUTO_ONE_THREAD_BELOW:
        # small runs: one thread (OpenMP barriers cost more than two threads gain, and far
        # more on a busy machine: measured 20x slower with 2 threads under load)
        torch.set_num_threads(1)
    state, step0, schedule = _start(sim, c, payload)
    meta = _metadata(sim, c, state)
    writer = _writer(sim, c, state, run_dir, resolved, meta)
    out, ckpt = c["output"], run_dir / "checkpoint.pt"
    try:
        state, info = sim.run(
            state,
            t_end=c["scene"]["t_end"],
            n_steps=out["max_steps"],
            writer=writer,
            every=out["every"],
            checkpoint_path=ckpt,
            checkpoint_every=out["checkpoint_every"],
            progress=out["progress"] and not os.environ.get("TORCHSPH_NO_PROGRESS") and rank0,
            step0=step0,
            schedule=schedule,
        )
    except BaseException:
        writer.flush()
        raise
    path = writer.close(consolidate=True)
    n_total = meta["n_particles"] if sim.domain is None else _global_count(sim, state.n)
    if rank0:
        print(_summary(sim, c, state, info, n_total, ckpt))
    return path


def _summary(sim, c: dict, state, info, n_total: int, ckpt: Path) -> str:
    """The run's summary line (before ``output: <path>``)."""
    per = info.seconds / max(info.steps, 1) / max(n_total, 1) * 1e6
    return (
        f"{c['scene']['name']}/{c['scheme']['name']}: {n_total} particles, {info.steps} steps "
        f"to t = {state.t:.6g} s in {info.seconds:.1f} s ({per:.2f} us/particle-step), "
        f"{info.neighbour_builds} neighbour builds; checkpoint: {ckpt}"
        + (f"; {sim.domain.world} ranks" if sim.domain is not None else "")
    )


def _global_count(sim, n: int) -> int:
    if sim.domain is None:
        return n
    import torch

    return int(sim.domain.allreduce(torch.tensor([n], dtype=torch.int64), "sum")[0])


def _distributed_argv(argv: list[str]) -> list[str]:
    """Under torchrun/mpirun: start the process group before Hydra runs and give every rank
    rank 0's run folder (the config's ``hydra.run.dir`` with rank 0's ``${now:...}``)."""
    import re
    import time
    from datetime import datetime

    from .distributed import comm

    if not comm.init():
        return argv
    if not any(a.startswith(("hydra.run.dir=", "++hydra.run.dir=")) for a in argv):
        from importlib.resources import files

        from omegaconf import OmegaConf

        raw = OmegaConf.to_container(OmegaConf.load(files("torchsph.conf") / "config.yaml"))
        pattern = raw.get("hydra", {}).get("run", {}).get("dir")
        if pattern:
            ts = datetime.fromtimestamp(comm.broadcast_object(time.time()))
            run_dir = re.sub(r"\$\{now:([^}]*)\}", lambda m: ts.strftime(m.group(1)), pattern)
            argv = [*argv, f"hydra.run.dir={run_dir}"]
    if comm.rank() != 0 and not any(a.startswith("hydra.output_subdir=") for a in argv):
        argv = [*argv, "hydra.output_subdir=null"]  # rank 0 writes the .hydra/ record
    return argv


def compose(overrides=(), *, hydra_config: bool = False):
    """The composed (unvalidated) config for ``overrides``, as the command line would build it
    (``hydra_config``: with the ``hydra`` node, e.g. ``hydra.run.dir``).

    For scripts and tests: ``Simulation.from_config(compose(["scene=hydrostatic"]))``.
    """
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    with initialize_config_module("torchsph.conf", version_base="1.3"):
        return hydra_compose("config", overrides=list(overrides), return_hydra_config=hydra_config)


def _with_restart_scene(argv: list[str]) -> list[str]:
    """``argv`` with ``scene=<the checkpoint's scene>`` for a ``restart=`` that names no scene:
    the composed defaults and the run folder (``runs/<scene>/...``) are the checkpoint's."""
    from .run.restart import stored_scene

    restart = [a.split("=", 1)[1] for a in argv if a.lstrip("+").startswith("restart=")]
    if not restart or any(a.lstrip("+").startswith(("scene=", "experiment=")) for a in argv):
        return argv
    name = stored_scene(restart[-1])
    return argv if name is None else [f"scene={name}", *argv]


def _composition_error(argv: list[str]) -> str | None:
    """What Hydra would refuse in ``argv`` (an unknown key without ``+``, a group option that
    does not exist, an override that does not parse), as one line naming the key or option
    and what is allowed; None when the overrides compose (or ``argv`` holds flags such as
    ``-m``, which Hydra handles itself)."""
    import re

    from hydra.errors import HydraException, MissingConfigException
    from omegaconf.errors import OmegaConfBaseException

    if any(a.startswith("-") for a in argv):
        return None
    try:
        compose(argv)
        return None
    except MissingConfigException as exc:
        msg = str(exc)
        m = re.search(r"Could not find '([^/']+)/([^']+)'", msg)
        if m is None:
            return msg.splitlines()[0]
        opts = re.findall(r"^\t(\S+)$", msg.split("Config search path")[0], flags=re.M)
        return f"{m.group(1)}={m.group(2)}: no such option; allowed {', '.join(opts)}"
    except (HydraException, OmegaConfBaseException) as exc:
        msg = str(exc)
        m = re.match(r"Could not override '([^']+)'", msg)
        if m is None:
            bad = [a for a in argv if not _parses(a)]
            return "; ".join([*(f"{a}: does not parse" for a in bad[:1]), *msg.splitlines()])
        return _unknown_key(m.group(1), argv)


def _parses(override: str) -> bool:
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    try:
        OverridesParser.create().parse_override(override)
        return True
    except HydraException:
        return False


def _unknown_key(key: str, argv: list[str]) -> str:
    """The message for an unknown ``key`` given without ``+``: the group's keys."""
    from omegaconf import OmegaConf

    group, _, name = key.rpartition(".")
    rest = [a for a in argv if a.split("=", 1)[0].lstrip("+~") != key]
    try:
        node = OmegaConf.select(compose(rest), group) if group else compose(rest)
        have = sorted(k for k in node if k != "hydra")
    except Exception:  # noqa: BLE001 - the other overrides fail too: no list of keys
        have = []
    if group == "scheme" and have:  # a renamed setting: name its new spelling
        from .schemes.registry import scheme_module

        renamed = getattr(scheme_module(node["name"]), "RENAMED_KEYS", {})
        if name in renamed:
            value = next(a.split("=", 1)[1] for a in argv if a.split("=", 1)[0] == key)
            return (
                f"{key}: renamed to scheme.{renamed[name]} (one spelling per setting); "
                f"use scheme.{renamed[name]}={value}"
            )
    known = f"; {group or 'the config'} has {', '.join(have)}" if have else ""
    return (
        f"{key}: unknown key{known} (a key the config does not set is added with a +, "
        f"+{key}=..., and then checked against what the {group or 'config'} takes)"
    )


SWEEP_FAILED_MAX_RC = 125  # a sweep's exit code: the number of failed jobs, at most this


def _hydra_main(argv: list[str]) -> int:
    import hydra
    from hydra.core.hydra_config import HydraConfig

    argv = _with_restart_scene(argv)
    refused = _composition_error(argv) or _run_dir_error(argv)
    if refused is not None:  # before Hydra, which would print it with exit 1
        print(f"torchsph: error: {refused}", file=sys.stderr)
        return 2
    jobs: list[str | None] = []  # per job: None (done) or its failure line

    @hydra.main(config_path="pkg://torchsph.conf", config_name="config", version_base="1.3")
    def task(cfg) -> None:
        hc = HydraConfig.get()
        failure = _run_job(cfg, hc, sweep=hc.mode.name == "MULTIRUN")
        jobs.append(failure)

    saved = sys.argv
    sys.argv = [saved[0], *argv]
    try:
        task()
    except SystemExit as exc:  # Hydra and the task exit through SystemExit: return the code
        code = exc.code
        return code if isinstance(code, int) else (0 if code is None else 1)
    finally:
        sys.argv = saved
    failed = [f for f in jobs if f is not None]
    if not failed:
        return 0
    print(f"torchsph: {len(failed)} of {len(jobs)} jobs failed:", file=sys.stderr)
    for line in failed:
        print(f"  {line}", file=sys.stderr)
    print(f"{len(failed)} of {len(jobs)} jobs failed", file=sys.stderr)
    return min(len(failed), SWEEP_FAILED_MAX_RC)


def _run_job(cfg, hc, *, sweep: bool) -> str | None:
    """Run one (Hydra) job; None when it finished (``output: <path>`` printed), else its
    failure line. A single run exits (2: config, 3: simulation failed, 130: interrupted); a
    sweep job's failure is printed with its overrides and returned, so the sweep goes on
    (only an interrupt stops it)."""
    import traceback

    from .distributed import comm
    from .errors import ConfigError, RunInterrupted, SimulationError
    from .io.checkpoint import CheckpointError

    overrides = list(hc.overrides.task)
    try:
        path = run_from_config(cfg, Path(hc.runtime.output_dir), overrides=overrides)
    except RunInterrupted as exc:
        print(f"torchsph: {exc}", file=sys.stderr)
        raise SystemExit(130) from None
    except (ConfigError, CheckpointError) as exc:
        message, code = f"error: {exc}", 2
    except SimulationError as exc:
        message, code = f"simulation failed: {exc}", 3
    except Exception as exc:  # noqa: BLE001 - a sweep records it and goes on
        if not sweep:
            raise
        traceback.print_exc()
        message, code = f"failed: {type(exc).__name__}: {exc}", 1
    else:
        if comm.rank() == 0:
            print(f"output: {path}", flush=True)
        return None
    if not sweep:
        print(f"torchsph: {message}", file=sys.stderr)
        raise SystemExit(code)
    line = f"job {hc.job.num} ({' '.join(overrides)}): {message}"
    print(f"torchsph: {line}", file=sys.stderr)
    return line


def _run_dir_error(argv: list[str]) -> str | None:
    """Why the run folder (``hydra.run.dir``; with ``-m`` ``hydra.sweep.dir``) cannot be
    written (a path through an existing file, a folder that is not writable), as one line; None
    when it can, or when ``argv`` holds other flags (``--cfg``, ``--help``...)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from omegaconf import OmegaConf

    sweep = any(a in ("-m", "--multirun") for a in argv)
    overrides = [a for a in argv if a not in ("-m", "--multirun")]
    if any(a.startswith("-") for a in overrides):
        return None
    parser = OverridesParser.create()
    overrides = [a for a in overrides if not parser.parse_override(a).is_sweep_override()]
    key = "hydra.sweep.dir" if sweep else "hydra.run.dir"
    try:
        path = Path(str(OmegaConf.select(compose(overrides, hydra_config=True), key)))
    except Exception:  # noqa: BLE001 - Hydra reports what does not compose
        return None
    return path_problem(key, path)


def _writable(folder: Path) -> bool:
    return os.access(folder, os.W_OK | os.X_OK)


def path_problem(key: str, path: Path, writable=_writable) -> str | None:
    """What stops a run writing into folder ``path`` (named by config key ``key``): an
    existing file on the way, or the deepest existing folder not ``writable``; None if
    nothing."""
    for q in [path, *path.parents]:
        if not os.path.lexists(q):
            continue
        if not q.is_dir():
            where = "" if q == path else ", on the way,"
            return (
                f"{key} = {path}: {q}{where} is an existing file, not a folder (pick another {key})"
            )
        if not writable(q):
            return f"{key} = {path}: folder {q} is not writable (pick another {key})"
        return None
    return None


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in VIZ_COMMANDS:
        from . import viz

        return viz.main(argv)
    if argv and argv[0] in OTHER_COMMANDS:
        return _other_command(argv)
    if "--help" in argv or "-h" in argv:
        print(catalog.help_text())
        return 0
    if "--version" in argv:
        print(catalog.version_text())
        return 0
    from .distributed.launch import launcher

    if launcher() is None:
        return _hydra_main(argv)
    from .distributed import comm

    try:  # torchrun / mpirun: a failing rank exits non-zero and the launcher stops the rest
        return _hydra_main(_distributed_argv(argv))
    finally:
        comm.shutdown()


def _other_command(argv: list[str]) -> int:
    """``torchsph validate|export|list ...``."""
    if argv[0] == "list":
        return catalog.list_main(argv[1:])
    if argv[0] == "export":
        from .commands import export

        return export.main(argv[1:])
    from . import validate

    return validate.main(argv[1:])


def entry() -> None:  # pragma: no cover
    sys.exit(main())


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
