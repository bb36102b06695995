"""Command line: ``torchsph [hydra overrides]`` runs a simulation (``-m``: a sweep, every job
run, the failures counted); ``torchsph plot|animate|report RUN`` makes pictures of a run,
``validate`` compares it with an experiment, ``export`` writes its series as CSV, ``list``
names the config groups' options; ``--help`` and ``--version`` describe the app.

A run prints what it runs at the start (:func:`torchsph.logs.banner`) and where its files
are at the end (:func:`torchsph.logs.end_message`); the last line on standard output is ``output: <path of the HDF5 file>``.
Warnings and errors go to standard error as one line each and, with the banner and the end
message, into ``<run folder>/torchsph.log`` (:mod:`torchsph.logs`).
"""

from __future__ import annotations

import os
import re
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


def run_from_config(cfg, run_dir: Path, overrides=None, *, record=None, log=None) -> Path:
    """Run the composed config, writing into ``run_dir``; returns the HDF5 path.

    ``overrides``: the command line's Hydra overrides; with ``restart`` the keys they do not
    name come from the checkpoint's config (None: ``cfg`` as given, checked against it).
    ``record``: {relative path: text} written into ``run_dir`` once the run is accepted (the
    Hydra record ``.hydra/*.yaml``); ``log``: the :class:`~torchsph.logs.RunLog` to attach
    to the run folder. Nothing is written into ``run_dir`` before the checks (a refused run
    leaves it as it was); every write there fails on a full disk as DiskFullError (exit 3)."""
    import torch
    from omegaconf import OmegaConf

    from .config.validate import validate
    from .distributed import comm
    from .io.files import write_text_atomic
    from .logs import banner, end_message, summary_line
    from .run.restart import check_time
    from .simulation import Simulation
    from .viz.last_frame import run_picture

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
        for rel, text in (record or {}).items():
            write_text_atomic(run_dir / rel, text)
        write_text_atomic(run_dir / "config_resolved.yaml", resolved)
    if log is not None:
        log.attach(run_dir)
    sim = Simulation.from_config(c)
    if c["runtime"]["threads"] == 0 and sim.scene.state.n < AUTO_ONE_THREAD_BELOW:
        # small runs: one thread (OpenMP barriers cost more than two threads gain, and far
        # more on a busy machine: measured 20x slower with 2 threads under load)
        torch.set_num_threads(1)
    state, step0, schedule = _start(sim, c, payload)
    meta = _metadata(sim, c, state)
    if rank0:
        _say(log, banner(c, meta, run_dir, payload))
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
        files = {"file": path, "ParaView": path.with_suffix(".xdmf")}
        if path.suffix == ".xdmf":  # per-rank files: their assembling XDMF
            files = {"ParaView": path}
        if out["picture"]:
            files["picture"] = run_picture(path)
        files["checkpoint"] = ckpt
        ranks = None if sim.domain is None else sim.domain.world
        _say(log, end_message(summary_line(c, state.t, info, n_total, ranks), files), end=True)
    return path


def _say(log, text: str, *, end: bool = False) -> None:
    """Print ``text`` (standard output) and keep it in the run's log file: at the start a
    full disk stops the run (DiskFullError, exit 3), at the ``end`` it does not (the run's
    files are written)."""
    import logging

    print(text, flush=True)
    if log is None:
        return
    if end:
        log.note(logging.INFO, text, console=False)
    else:
        log.logger.info(text, extra={"console": False})


def _global_count(sim, n: int) -> int:
    if sim.domain is None:
        return n
    import torch

    return int(sim.domain.allreduce(torch.tensor([n], dtype=torch.int64), "sum")[0])


def _distributed_argv(argv: list[str]) -> list[str]:
    """Under torchrun/mpirun: start the process group before Hydra runs and give every rank
    rank 0's run folder (the config's ``hydra.run.dir`` with rank 0's ``${now:...}``)."""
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


def _composition_error(argv: list[str]) -> str | None:
    """What Hydra would refuse in ``argv`` (an unknown key without ``+``, a group option that
    does not exist, an override that does not parse), as one line naming the key or option
    and what is allowed; None when the overrides compose (or ``argv`` holds flags such as
    ``-m``, which Hydra handles itself)."""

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


# Hydra writes nothing into the run folder itself (a refused run must leave it as it was): no
# .hydra/ record (the run writes it once accepted, :func:`hydra_record`), no job log (the run's
# own torchsph.log, :mod:`torchsph.logs`)
HYDRA_QUIET = ("hydra.output_subdir=null", "hydra/job_logging=none")


def _record_subdir(argv: list[str]) -> str | None:
    """The folder of the Hydra record in the run folder: ``hydra.output_subdir`` as given
    (``null``: none), else Hydra's default ``.hydra``."""
    given = [a.split("=", 1)[1] for a in argv if a.lstrip("+").startswith("hydra.output_subdir=")]
    if not given:
        return ".hydra"
    return None if given[-1] in ("null", "None", "") else given[-1].strip("'\"")


def hydra_record(cfg, subdir: str | None) -> dict[str, str]:
    """{path in the run folder: text} of the record Hydra would have written (``config.yaml``,
    ``hydra.yaml``, ``overrides.yaml`` under ``subdir``), without :data:`HYDRA_QUIET`."""
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf

    if subdir is None:
        return {}
    full = OmegaConf.to_container(HydraConfig.instance().cfg, resolve=False)  # a plain copy
    h = full["hydra"]
    h["output_subdir"] = subdir
    h["overrides"]["hydra"] = [o for o in h["overrides"]["hydra"] if o not in HYDRA_QUIET]
    return {
        f"{subdir}/config.yaml": OmegaConf.to_yaml(cfg),
        f"{subdir}/hydra.yaml": OmegaConf.to_yaml(full),
        f"{subdir}/overrides.yaml": OmegaConf.to_yaml(h["overrides"]["task"]),
    }


def _hydra_main(argv: list[str]) -> int:
    import hydra
    from hydra.core.hydra_config import HydraConfig

    from .run.restart import with_restart_scene

    argv = with_restart_scene(argv)
    refused = _composition_error(argv) or _run_dir_error(argv)
    if refused is not None:  # before Hydra, which would print it with exit 1
        print(f"torchsph: error: {refused}", file=sys.stderr)
        return 2
    jobs: list[str | None] = []  # per job: None (done) or its failure line
    subdir = _record_subdir(argv)

    @hydra.main(config_path="pkg://torchsph.conf", config_name="config", version_base="1.3")
    def task(cfg) -> None:
        hc = HydraConfig.get()
        failure = _run_job(cfg, hc, sweep=hc.mode.name == "MULTIRUN", subdir=subdir)
        jobs.append(failure)

    saved = sys.argv
    given = {a.lstrip("+").split("=", 1)[0] for a in argv}
    quiet = [a for a in argv if not a.lstrip("+").startswith("hydra.output_subdir=")]
    # a job log asked for on purpose (hydra/job_logging=default) is Hydra's to write
    quiet += [q for q in HYDRA_QUIET if q.startswith("hydra.") or q.split("=")[0] not in given]
    sys.argv = [saved[0], *quiet]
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


def _run_job(cfg, hc, *, sweep: bool, subdir: str | None = ".hydra") -> str | None:
    """Run one (Hydra) job; None when it finished (``output: <path>`` printed), else its
    failure line. A single run exits (2: config, 3: simulation failed, 130: interrupted); a
    sweep job's failure is printed with its overrides and returned, so the sweep goes on
    (only an interrupt stops it). Messages: :class:`~torchsph.logs.RunLog` (rank 0)."""
    import logging

    from .distributed import comm
    from .logs import RunLog

    with RunLog(rank=comm.rank()) as log:
        failure = _job(cfg, hc, sweep=sweep, record=hydra_record(cfg, subdir), log=log)
        if failure is not None:
            log.note(logging.ERROR, failure[1], console=False)
            if not sweep:
                print(f"torchsph: {failure[1]}", file=sys.stderr)
                raise SystemExit(failure[0])
    if failure is None:
        return None
    line = f"job {hc.job.num} ({' '.join(hc.overrides.task)}): {failure[1]}"
    print(f"torchsph: {line}", file=sys.stderr)
    return line


def _job(cfg, hc, *, sweep: bool, record: dict, log) -> tuple[int, str] | None:
    """:func:`run_from_config` for one job: None when it finished, else (exit code, message);
    exits 130 at once on an interrupt (rank 0 says so)."""
    import logging
    import traceback

    from .distributed import comm
    from .errors import ConfigError, RunInterrupted, SimulationError
    from .io.checkpoint import CheckpointError

    overrides = list(hc.overrides.task)
    run_dir = Path(hc.runtime.output_dir)
    try:
        path = run_from_config(cfg, run_dir, overrides=overrides, record=record, log=log)
    except RunInterrupted as exc:
        log.note(logging.ERROR, str(exc), console=False)
        if comm.rank() == 0:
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
    return code, message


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
    from .run.restart import with_restart_dir

    argv = with_restart_dir(argv)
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
