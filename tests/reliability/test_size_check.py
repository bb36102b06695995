"""The size check before allocation: a run that cannot fit the device's memory is refused
with exit 2, naming N, the estimate and what is available (issue 24 item 4)."""

import re
import warnings

import pytest
import torch

from tests.cli_runs import run_cli
from torchsph.cli import compose
from torchsph.config.validate import validate
from torchsph.run import Simulation
from torchsph.run.memory import available_bytes, bytes_needed
from torchsph.scenes.estimate import estimate_count


def test_a_run_too_large_for_memory_is_refused(tmp_path, capsys):
    rc, _ = run_cli(tmp_path, "big", ["scene.dx=1e-5"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert re.search(r"N = [\d.]+e\+(08|09)", err), err
    assert "GB" in err and "available" in err and "Traceback" not in err, err


@pytest.mark.parametrize(
    "scene, dx",
    [
        ("dam_break", 0.004),
        ("taylor_green", 0.004),
        ("hydrostatic", 0.002),
        ("viscous_gravity_current", 0.01),
        ("step_tank", 0.002),
    ],
)
def test_the_count_estimate_is_within_a_factor_1_5(scene, dx):
    c = validate(compose([f"scene={scene}", f"scene.dx={dx}"]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sim = Simulation.from_config(c)
    sc = dict(c["scene"])
    name, dx = sc.pop("name"), sc.pop("dx")
    support = sim.neighbours.kernel.support
    est = estimate_count(name, dx=dx, support=support, min_coarse=300, **sc)
    n = sim.scene.state.n
    assert est is not None and n / 1.5 < est < 1.5 * n, (est, n)


def test_memory_figures():
    assert available_bytes(torch.device("cpu")) > 0
    assert bytes_needed(1e6, scheme="wcsph", dim=2, dtype="float64") > 1e9
