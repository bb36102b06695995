"""Configuration validation: the composed defaults pass; every bad key or value is refused
before any work, naming the key, the value and what is allowed."""

from __future__ import annotations

import pytest

from torchsph.cli import compose
from torchsph.config import ConfigError
from torchsph.config.keys import check_group, integer, number, string
from torchsph.config.validate import validate
from torchsph.schemes import registry


@pytest.mark.parametrize("scheme", sorted(registry.SCHEMES))
def test_defaults_validate_for_every_scheme(scheme):
    c = validate(compose([f"scheme={scheme}"]))
    assert c["scheme"]["name"] == scheme
    assert c["scene"]["name"] == "dam_break"
    assert set(c) >= {"scene", "scheme", "kernel", "neighbours", "runtime", "output"}


def test_unknown_key_names_the_allowed_keys():
    with pytest.raises(ConfigError, match=r"scheme\.bogus: unknown key; allowed keys are \["):
        validate(compose(["+scheme.bogus=1"]))


@pytest.mark.parametrize(
    "override,words",
    [
        ("scene.dx=-0.01", ["scene.dx = -0.01", "> 0"]),
        ("runtime.dtype=float16", ["runtime.dtype", "float16", "float32"]),
        ("kernel.h_factor=5", ["kernel.h_factor = 5", "[1, 3]"]),
        ("neighbours.max_lost=2", ["neighbours.max_lost = 2", "[0, 1]"]),
        ("scene.t_end=inf", ["scene.t_end", "finite value"]),
        ("output.fields=[]", ["output.fields = []", "must include x"]),
        ("output.fields=[x,bogus]", ["unknown ['bogus']"]),
    ],
)
def test_bad_values_are_refused_naming_key_and_allowed(override, words):
    with pytest.raises(ConfigError) as err:
        validate(compose([override]))
    for w in words:
        assert w in str(err.value), (w, str(err.value))


def test_renamed_scheme_key_names_the_new_key(monkeypatch):
    mod = registry.scheme_module("wcsph")
    monkeypatch.setattr(mod, "RENAMED_KEYS", {"old_name": "new_name"}, raising=False)
    cfg = compose(["+scheme.old_name=3"])
    with pytest.raises(ConfigError, match=r"scheme\.old_name: renamed to scheme\.new_name"):
        validate(cfg)


def test_unknown_scheme_lists_the_registered_ones():
    cfg = compose([])
    cfg = dict(validate(cfg))
    cfg["scheme"] = {"name": "ispx"}
    with pytest.raises(
        ConfigError, match=r"scheme\.name = 'ispx': allowed \['wcsph', 'isph', 'vms', 'stokes'\]"
    ):
        validate(cfg)


def test_check_group_types_nulls_and_missing():
    spec = {"n": integer(lambda v: v > 0, "an integer > 0"), "s": string({"a", "b"}, nullable=True)}
    assert check_group("g", {"n": 2, "s": None}, spec) == {"n": 2, "s": None}
    with pytest.raises(ConfigError, match=r"g\.n = True: expected an integer > 0"):
        check_group("g", {"n": True, "s": "a"}, spec)  # a bool is not an integer
    with pytest.raises(ConfigError, match=r"g\.n = 0: expected an integer > 0"):
        check_group("g", {"n": 0, "s": "a"}, spec)
    with pytest.raises(ConfigError, match=r"g\.s: missing; expected one of \['a', 'b'\]"):
        check_group("g", {"n": 1}, spec)
    with pytest.raises(ConfigError, match=r"g\.x = null: expected a number"):
        check_group("g", {"x": None}, {"x": number()})


def test_taylor_green_takes_the_stable_nu_key():
    """scene.nu (README's stable interface) sets the Taylor-Green viscosity; Re follows."""
    from torchsph.scenes import build_scene

    c = validate(compose(["scene=taylor_green", "scene.nu=0.004", "scene.dx=0.1"]))
    sc = dict(c["scene"])
    scene = build_scene(sc.pop("name"), support=0.26, **sc)
    assert scene.nu == 0.004 and scene.info["Re"] == pytest.approx(250.0)
    c = validate(compose(["scene=taylor_green", "scene.dx=0.1"]))  # nu null: from Re
    sc = dict(c["scene"])
    assert build_scene(sc.pop("name"), support=0.26, **sc).nu == pytest.approx(0.01)
    with pytest.raises(ConfigError, match=r"scene\.nu = -1"):
        validate(compose(["scene=taylor_green", "scene.nu=-1"]))


def test_disorder_is_bounded():
    with pytest.raises(ConfigError, match=r"scene\.disorder = 0.7: expected a fraction of dx in"):
        validate(compose(["scene=taylor_green", "scene.disorder=0.7"]))
