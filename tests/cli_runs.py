"""Helpers shared by the command-line and run-loop tests: a small hydrostatic tank run through
``torchsph.cli.main`` into a given run folder."""

from torchsph.cli import main

BASE = [
    "scene=hydrostatic",
    "scene.dx=0.05",
    "scene.H=0.3",
    "scene.W=0.3",
    "runtime.threads=1",
    "output.progress=false",
    "output.picture=false",  # the end-of-run PNG: tests/cli/test_picture.py
]


def run_cli(tmp_path, name, args):
    """``torchsph BASE args hydra.run.dir=tmp_path/name``: (exit code, run folder)."""
    run_dir = tmp_path / name
    rc = main([*BASE, *args, f"hydra.run.dir={run_dir}"])
    return rc, run_dir
