"""The end of a CLI run (issue 25, item 2): the PNG of the last frame beside the run file by
default (``output.picture``), named in the end block; ``experiment=first_run`` (``make run``)
composes and validates."""

from __future__ import annotations

import numpy as np

from tests.cli_runs import BASE
from torchsph.cli import compose, main
from torchsph.config.validate import validate


def test_a_run_ends_with_the_picture_of_its_last_frame(tmp_path, capsys):
    base = [a for a in BASE if not a.startswith("output.picture")]
    rc = main([*base, "scene.t_end=0.02", f"hydra.run.dir={tmp_path / 'run'}"])
    assert rc == 0
    png = tmp_path / "run" / "hydrostatic.png"
    out = capsys.readouterr().out
    assert png.is_file() and "picture:" in out and str(png.resolve()) in out
    import matplotlib.image as mpimg

    img = mpimg.imread(png)
    assert img.shape[1] == 960 and np.asarray(img[..., :3]).std() > 0.05  # drawn, not blank


def test_no_picture_when_turned_off(tmp_path):
    rc = main([*BASE, "scene.t_end=0.02", f"hydra.run.dir={tmp_path / 'run'}"])
    assert rc == 0 and not (tmp_path / "run" / "hydrostatic.png").exists()


def test_the_first_run_experiment():
    c = validate(compose(["experiment=first_run"]))
    assert c["scene"]["name"] == "dam_break" and c["scheme"]["name"] == "wcsph"
    assert c["scene"]["dx"] == 0.02 and c["scene"]["t_end"] == 0.7 and c["output"]["picture"]
