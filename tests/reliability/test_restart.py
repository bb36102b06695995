"""``restart=``: the checkpoint's own config, refusals of contradicting overrides and of
per-rank failure checkpoints (issue 24 item 2)."""

import shutil

import h5py
import pytest

from torchsph.cli import main

TG = ["scene=taylor_green", "scene.dx=0.1", "runtime.threads=1", "output.progress=false"]
RUN = ["runtime.threads=1", "output.progress=false", "output.max_steps=3"]


@pytest.fixture(scope="module")
def tg_checkpoint(tmp_path_factory):
    """A 5-step Taylor-Green run at dx = 0.1: its checkpoint."""
    run_dir = tmp_path_factory.mktemp("tg") / "run"
    assert main([*TG, "output.max_steps=5", f"hydra.run.dir={run_dir}"]) == 0
    return run_dir / "checkpoint.pt"


def test_restart_continues_the_checkpoints_scene(tmp_path, tg_checkpoint):
    """Without scene=taylor_green the restart is still Taylor-Green at the stored dx."""
    rc = main([*RUN, f"restart={tg_checkpoint}", f"hydra.run.dir={tmp_path / 'more'}"])
    assert rc == 0
    with h5py.File(tmp_path / "more" / "taylor_green.h5", "r") as f:
        assert f.attrs["scene"] == "taylor_green" and f.attrs["dx"] == 0.1
    assert not (tmp_path / "more" / "dam_break.h5").exists()


def test_restart_keeps_stored_keys_when_the_scene_is_repeated(tmp_path, tg_checkpoint):
    rc = main([*RUN, "scene=taylor_green", f"restart={tg_checkpoint}", f"hydra.run.dir={tmp_path}"])
    assert rc == 0  # the scene's default dx (not 0.1) is not taken as a contradiction


@pytest.mark.parametrize(
    "override, words",
    [
        ("scene=dam_break", ["scene = dam_break", "taylor_green"]),
        ("scene.dx=0.05", ["scene.dx = 0.05", "scene.dx = 0.1"]),
        ("scene.L=1.2", ["particles", "geometry"]),
    ],
)
def test_restart_refuses_a_contradiction(tmp_path, capsys, tg_checkpoint, override, words):
    rc = main([*RUN, override, f"restart={tg_checkpoint}", f"hydra.run.dir={tmp_path}"])
    err = capsys.readouterr().err
    assert rc == 2, err
    for w in [*words, str(tg_checkpoint)]:
        assert w in err, (w, err)


def test_restart_refuses_a_per_rank_failure_checkpoint(tmp_path, capsys, tg_checkpoint):
    part = tg_checkpoint.with_name("checkpoint.failed.rank1.pt")
    shutil.copy(tg_checkpoint, part)
    try:
        rc = main([*RUN, f"restart={part}", f"hydra.run.dir={tmp_path}"])
    finally:
        part.unlink()
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "rank 1" in err and f"restart={tg_checkpoint}" in err, err


def test_a_key_given_on_purpose_wins(tmp_path, tg_checkpoint):
    rc = main(
        [*RUN[:2], "scene.t_end=0.02", f"restart={tg_checkpoint}", f"hydra.run.dir={tmp_path}"]
    )
    assert rc == 0
    with h5py.File(tmp_path / "taylor_green.h5", "r") as f:
        assert max(f["frames"][k].attrs["t"] for k in f["frames"]) == pytest.approx(0.02)


def test_a_checkpoint_from_before_a_new_key_restarts(tmp_path, tg_checkpoint):
    """A stored config lacking a key added since takes that key's default."""
    from omegaconf import OmegaConf

    from torchsph.io.checkpoint import load_checkpoint, save_checkpoint

    payload = load_checkpoint(tg_checkpoint)
    cfg = OmegaConf.to_container(OmegaConf.create(payload["config"]))
    dropped = next(k for k in cfg["scheme"] if k != "name")
    del cfg["scheme"][dropped]
    old = save_checkpoint(tmp_path / "old.pt", {**payload, "config": OmegaConf.to_yaml(cfg)})
    rc = main([*RUN, f"restart={old}", f"hydra.run.dir={tmp_path / 'run'}"])
    assert rc == 0


def test_the_restart_folder_is_named_after_the_checkpoints_scene(
    tmp_path, monkeypatch, tg_checkpoint
):
    monkeypatch.chdir(tmp_path)
    assert main([*RUN, f"restart={tg_checkpoint}"]) == 0
    assert [p.name for p in (tmp_path / "runs").iterdir()] == ["taylor_green"]


def test_a_restart_past_t_end_is_refused(tmp_path, capsys, tg_checkpoint):
    rc = main([*RUN, "scene.t_end=0.01", f"restart={tg_checkpoint}", f"hydra.run.dir={tmp_path}"])
    err = capsys.readouterr().err
    assert rc == 2 and "scene.t_end = 0.01" in err and "nothing to continue" in err, err


def test_a_rank_part_is_told_by_its_payload_too(tmp_path):
    """A renamed per-rank failure checkpoint is still known by its ``part`` entry."""
    from torchsph.errors import ConfigError
    from torchsph.run.restart import refuse_rank_part

    with pytest.raises(ConfigError, match="rank 1 of 4"):
        refuse_rank_part(tmp_path / "renamed.pt", {"part": {"rank": 1, "world": 4}})
    refuse_rank_part(tmp_path / "checkpoint.pt", {})  # a whole checkpoint passes
