"""What the command line offers: the help page, ``--version`` and ``torchsph list GROUP``.

Every option and its one line come from the shipped configs (``torchsph.conf``): the files of
each group folder and the first sentence of each file's leading comment.
"""

from __future__ import annotations

import re
import sys
from importlib.resources import files

from ..io.files import torchsph_version

# ``torchsph list NAME`` -> config group
LISTS = {
    "scenes": "scene",
    "schemes": "scheme",
    "experiments": "experiment",
    "solvers": "solver",
    "kernels": "kernel",
}

# groups on the help page, in the order of conf/config.yaml's defaults
GROUPS = ("scene", "scheme", "solver", "kernel", "neighbours", "runtime", "output", "experiment")

SUBCOMMANDS = (
    ("plot", "RUN [--field F] [--t T]: one frame as a PNG"),
    ("animate", "RUN [--field F]: the frames as a movie"),
    ("report", "RUN: the run's time series (solver, diagnostics, probes) as a figure"),
    ("validate", "lobovsky RUN: compare a dam break with Lobovsky et al. (2014)"),
    ("export", "RUN --probes|--diagnostics|--solver [--out FILE.csv]: a series as CSV"),
    ("list", "[scenes|schemes|experiments|solvers|kernels]: options with one line each"),
)

_SENTENCE_END = re.compile(r"(?<!\bal)\.(?=\s|$)")  # not "et al."


def summary(text: str) -> str:
    """The first sentence of a yaml file's leading comment (``# @package`` lines skipped)."""
    lines = []
    for line in text.splitlines():
        s = line.strip()
        if not s.startswith("#"):
            break
        s = s.lstrip("#").strip()
        if not s.startswith("@package"):
            lines.append(s)
    para = " ".join(lines)
    m = _SENTENCE_END.search(para)
    return para[: m.start()] if m else para


def options(group: str) -> dict[str, str]:
    """Option name -> one line, for config group ``group`` (``scene``, ``scheme``, ...)."""
    folder = files("torchsph.conf") / group
    found = {
        p.name.removesuffix(".yaml"): summary(p.read_text())
        for p in folder.iterdir()
        if p.name.endswith(".yaml")
    }
    return dict(sorted(found.items()))


def defaults() -> dict[str, str]:
    """Group -> default option, from the defaults list of ``conf/config.yaml``."""
    from omegaconf import OmegaConf

    raw = OmegaConf.to_container(OmegaConf.load(files("torchsph.conf") / "config.yaml"))
    found = {}
    for entry in raw.get("defaults", []):
        if isinstance(entry, dict):
            for key, value in entry.items():
                found[key.removeprefix("optional ")] = value
    return found


def _table(rows: dict[str, str], indent: str = "    ") -> list[str]:
    width = max((len(k) for k in rows), default=0)
    return [f"{indent}{k:<{width}}  {v}" for k, v in rows.items()]


def help_text() -> str:
    """The app's help page (``torchsph --help``)."""
    out = [
        f"torchsph {torchsph_version()}: smoothed particle hydrodynamics in PyTorch "
        "(explicit WCSPH, projection ISPH, VMS implicit), configured with Hydra.",
        "",
        "Usage:",
        "  torchsph [GROUP=OPTION ...] [KEY=VALUE ...]   run a simulation (last line: output: PATH)",
        "  torchsph -m KEY=A,B ...                       sweep: one run per combination",
        "  torchsph SUBCOMMAND ...                       work with a finished run",
        "  torchsph --help | --hydra-help | --version",
        "",
        "Example:  torchsph scene=taylor_green scheme=isph scene.t_end=0.5 runtime.dtype=float64",
        "",
        "Subcommands (each takes --help):",
        *_table(dict(SUBCOMMANDS), "  "),
        "",
        "Config groups (GROUP=OPTION; * the default, from conf/config.yaml):",
    ]
    chosen = defaults()
    for group in GROUPS:
        rows = {
            ("* " if chosen.get(group) == k else "  ") + k: v for k, v in options(group).items()
        }
        out += [f"  {group}:", *_table(rows, "  ")]
    out += [
        "",
        "Every key, its value and its meaning:",
        "  torchsph --cfg job [overrides]    the composed config (add --resolve for values)",
        "  conf/<group>/<option>.yaml        each key with its unit and meaning as a comment",
        "  docs/usage.md                     the command line, run folders, restarts, sweeps",
        "Hydra's own options (launchers, sweeps, logging): torchsph --hydra-help",
    ]
    return "\n".join(out)


def version_text() -> str:
    """``torchsph <version>`` and the torch version (``torchsph --version``)."""
    import torch

    return f"torchsph {torchsph_version()}\ntorch {torch.__version__}"


def list_main(argv: list[str]) -> int:
    """``torchsph list [NAME ...]``: each option of the named groups (all without a name)
    with its one line; exit 2 for an unknown name."""
    names = argv or list(LISTS)
    bad = [n for n in names if n not in LISTS]
    if bad:
        print(
            f"torchsph list: error: {bad[0]!r}: no such list; allowed {', '.join(LISTS)}",
            file=sys.stderr,
        )
        return 2
    for i, name in enumerate(names):
        if len(names) > 1:
            print(("\n" if i else "") + f"{name} ({LISTS[name]}=OPTION):")
        print("\n".join(_table(options(LISTS[name]), "  " if len(names) > 1 else "")))
    return 0
