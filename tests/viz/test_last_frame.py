"""write_last_frame: the PNG of a run's last frame (output.picture) exists, is 960 px wide, and
shows coloured fluid beside grey walls, for a 2D run file written by RunWriter (2-D vectors
stored padded) and a 3D run (side view)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from matplotlib.image import imread

from torchsph.io import RunWriter
from torchsph.state import WALL, make_state
from torchsph.viz.last_frame import PICTURE_DPI, write_last_frame
from torchsph.viz.render import WALL_RGBA

CONFIG = "scene:\n  name: dam_break\n  dx: 0.02\n"


def _tank(dim: int, dx: float = 0.02):
    """A water column (0.6 x 0.3 [x 0.1] m) with one wall layer at the bottom and the left;
    about 3,000 particles in 2-D."""
    axes = [torch.arange(-dx / 2, 0.6, dx), torch.arange(-dx / 2, 0.3, dx)]
    if dim == 3:
        axes.insert(1, torch.arange(dx / 2, 0.1, dx))
    x = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, dim).double()
    wall = (x[:, 0] < 0) | (x[:, -1] < 0)
    return x, wall.to(torch.int8) * WALL


def _run(path, dim: int, dx: float):
    x, kind = _tank(dim, dx)
    with RunWriter(path, config_yaml=CONFIG, metadata={"scene": "dam_break"}, fsync=False) as w:
        for k, t in enumerate((0.0, 0.1, 0.2)):
            v = torch.zeros_like(x)
            v[:, 0] = (k + 1) * x[:, -1] * (kind == 0)  # speed grows with height and time
            w.write_frame(make_state(x, rho0=1000.0, dx=dx, kind=kind, v=v).replace(t=t))
    return x.shape[0]


@pytest.mark.parametrize(("dim", "dx"), [(2, 0.0075), (3, 0.02)])
def test_last_frame_png_is_drawn(tmp_path, dim, dx):
    n = _run(tmp_path / "dam_break.h5", dim, dx)
    assert n > 2500 or dim == 3
    out = write_last_frame(tmp_path / "dam_break.h5", tmp_path / "pictures" / "dam_break.png")
    assert out == tmp_path / "pictures" / "dam_break.png" and out.is_file()
    img = imread(out)[..., :3]  # float RGB in [0, 1]
    height, width = img.shape[:2]
    assert width == 8 * PICTURE_DPI and 2.5 * PICTURE_DPI <= height <= 9 * PICTURE_DPI
    assert img.reshape(-1, 3).std(axis=0).min() > 0.05  # not blank
    spread = img.max(axis=2) - img.min(axis=2)
    assert (spread > 0.3).mean() > 0.05  # coloured (fluid) pixels: a good part of the picture
    grey = np.abs(img - np.array(WALL_RGBA[:3])).max(axis=2) < 0.02
    assert grey.sum() > 200  # the walls, grey
