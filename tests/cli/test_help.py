"""The app's own help page, ``--version`` and ``torchsph list``."""

import subprocess
import sys

import pytest
import torch

from torchsph.cli import main
from torchsph.commands import catalog
from torchsph.io.files import torchsph_version


def test_help_names_subcommands_groups_and_where_keys_are_documented(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("torchsph ")
    assert "powered by Hydra" not in out
    for sub in ("plot", "animate", "report", "validate", "export", "list"):
        assert f"\n  {sub} " in out, sub
    for group in catalog.GROUPS:
        assert f"  {group}:" in out
        for option in catalog.options(group):
            assert option in out, (group, option)
    assert "* dam_break" in out and "* wcsph" in out  # the defaults marked
    assert "Lobovsky et al. (2014) dam break (2D)" in out  # the yaml's first comment
    for where in ("--cfg job", "conf/<group>/<option>.yaml", "docs/usage.md", "--hydra-help"):
        assert where in out


def test_hydra_help_stays_reachable():
    proc = subprocess.run(
        [sys.executable, "-m", "torchsph", "--hydra-help"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "Hydra" in proc.stdout and "--multirun" in proc.stdout


def test_version_prints_torchsph_and_torch(capsys):
    assert main(["--version"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == f"torchsph {torchsph_version()}"
    assert lines[1] == f"torch {torch.__version__}"
    assert "Hydra" not in "".join(lines)


@pytest.mark.parametrize(
    ("name", "group", "expected"),
    [
        ("scenes", "scene", {"dam_break", "hydrostatic", "taylor_green", "poiseuille"}),
        ("schemes", "scheme", {"wcsph", "isph", "vms"}),
        ("experiments", "experiment", {"lobovsky_report"}),
        ("solvers", "solver", {"mgcg", "jacobi_cg", "mg_fgmres"}),
        ("kernels", "kernel", {"quintic_spline", "cubic_spline", "wendland_c2"}),
    ],
)
def test_list_prints_each_option_with_one_line(capsys, name, group, expected):
    assert main(["list", name]) == 0
    lines = capsys.readouterr().out.splitlines()
    shown = {line.split()[0]: line.split(None, 1)[1] for line in lines}
    assert expected <= set(shown) == set(catalog.options(group))
    assert all(text.strip() and not text.startswith("#") for text in shown.values())


def test_list_without_name_lists_every_group(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    for name in catalog.LISTS:
        assert f"{name} (" in out


def test_unknown_list_name_exits_2_naming_the_allowed(capsys):
    assert main(["list", "fluids"]) == 2
    err = capsys.readouterr().err
    assert "fluids" in err and all(n in err for n in catalog.LISTS)
    assert len(err.strip().splitlines()) == 1


def test_summary_is_the_first_sentence_of_the_leading_comment():
    text = "# @package _global_\n# After Smith et al. 2001 a tank. More.\n# x\nkey: 1\n"
    assert catalog.summary(text) == "After Smith et al. 2001 a tank"
    assert catalog.summary("key: 1\n") == ""
