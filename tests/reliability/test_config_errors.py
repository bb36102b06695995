"""Hydra-level configuration errors exit 2 naming the key or option and what is allowed; the
ISPH wall/operator incompatibility is a ConfigError before the first step (issue 24 item 5)."""

import pytest

from torchsph.cli import compose, main
from torchsph.config.validate import validate
from torchsph.errors import ConfigError


@pytest.mark.parametrize(
    "override, words",
    [
        ("scene.foo=1", ["scene.foo", "unknown key", "dx", "+scene.foo"]),
        ("scheme=ispx", ["scheme=ispx", "isph, stokes, vms, wcsph"]),
        ("scene.dx=[1", ["scene.dx=[1", "does not parse"]),
        # an old spelling on the command line (no +) names its new key
        ("scheme=vms scheme.fs_method=divergence", ["renamed to scheme.surface_method"]),
        ("scheme=wcsph scheme.alpha=0.1", ["use scheme.artificial_viscosity=0.1"]),
        ("scheme=isph scheme.alpha=0.1", ["renamed to scheme.density_relaxation"]),
    ],
)
def test_hydra_errors_exit_2(tmp_path, capsys, override, words):
    rc = main([*override.split(), "output.progress=false", f"hydra.run.dir={tmp_path}"])
    err = capsys.readouterr().err
    assert rc == 2, err
    for w in words:
        assert w in err, (w, err)
    assert "Traceback" not in err


def test_mirror_walls_with_consistent_operators_is_a_config_error(tmp_path, capsys):
    bad = ["scheme=isph", "scheme.walls=mirror", "scheme.operators=corrected"]
    with pytest.raises(ConfigError, match="scheme.walls=active"):
        validate(compose(bad))
    rc = main([*bad, "output.progress=false", f"hydra.run.dir={tmp_path}"])
    err = capsys.readouterr().err
    assert rc == 2 and "scheme.operators = corrected" in err, err
    assert not list(tmp_path.glob("*.h5"))  # refused before the first step
