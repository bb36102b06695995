"""``restart=``: the checkpoint's own config, refusals of contradicting overrides and of
per-rank failure checkpoints (issue 24 item 2)."""

import shutil

import h5py
import pytest

from torchsph.cli import main
from torchsph.io.checkpoint import load_checkpoint, save_checkpoint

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
    """A sweep of restarts (no single folder to continue in) goes to runs/<its scene>/."""
    monkeypatch.chdir(tmp_path)
    assert main(["-m", *RUN, f"restart={tg_checkpoint}"]) == 0
    assert [p.name for p in (tmp_path / "runs").iterdir()] == ["taylor_green"]


def _times(h5):
    with h5py.File(h5, "r") as f:
        frames = [float(f["frames"][k].attrs["t"]) for k in sorted(f["frames"])]
        return (
            frames,
            f["diagnostics"]["t"][()].tolist(),
            int(f["frames"][sorted(f["frames"])[-1]]["x"].shape[0]),
        )


def test_a_restart_continues_in_its_own_folder_and_file(tmp_path, monkeypatch, tg_checkpoint):
    """issue 25 item 4: restart=<dir>/checkpoint.pt without hydra.run.dir appends to <dir>'s
    own HDF5 file; frames the interrupted run wrote past the checkpoint are replaced, so the
    series is monotone; nothing is written under runs/."""
    run = tmp_path / "run"
    assert main([*TG, "output.max_steps=2", f"hydra.run.dir={run}"]) == 0  # step 2 ...
    ck2 = run / "checkpoint.step2.pt"
    shutil.copy(run / "checkpoint.pt", ck2)
    assert main([*TG, "output.max_steps=6", f"restart={ck2}", f"hydra.run.dir={run}"]) == 0
    before, _, _ = _times(run / "taylor_green.h5")  # ... and frames to step 8
    t2 = load_checkpoint(ck2)["state"]["t"]
    monkeypatch.chdir(tmp_path)
    assert main([*RUN[:2], "output.max_steps=1", f"restart={ck2}"]) == 0  # from step 2 again
    frames, diag, n = _times(run / "taylor_green.h5")
    assert not (tmp_path / "runs").exists()
    assert all(b < c for b, c in zip(frames, frames[1:])) and all(
        b < c for b, c in zip(diag, diag[1:])
    )
    assert frames[0] == 0.0 and [t for t in frames if t <= t2] == [t for t in before if t <= t2]
    assert frames[-1] == load_checkpoint(run / "checkpoint.pt")["state"]["t"] < before[-1]
    assert n == load_checkpoint(ck2)["state"]["x"].shape[0]


def test_an_explicit_run_folder_still_takes_the_restart(tmp_path, tg_checkpoint):
    rc = main([*RUN, f"restart={tg_checkpoint}", f"hydra.run.dir={tmp_path / 'other'}"])
    assert rc == 0
    frames, _, _ = _times(tmp_path / "other" / "taylor_green.h5")
    assert frames[0] == load_checkpoint(tg_checkpoint)["state"]["t"]  # the later frames only


def test_a_stale_interrupted_checkpoint_goes_once_passed(tmp_path, tg_checkpoint):
    """A continuation that writes a checkpoint at or past the folder's checkpoint.interrupted.pt
    removes it (and logs so); one that has not reached it yet keeps it."""
    run = tmp_path / "run"
    shutil.copytree(tg_checkpoint.parent, run)
    stop = run / "checkpoint.interrupted.pt"
    shutil.copy(run / "checkpoint.pt", stop)  # step 5
    start = run / "checkpoint.step5.pt"
    shutil.copy(run / "checkpoint.pt", start)
    payload = load_checkpoint(stop)
    payload["state"]["t"] = payload["state"]["t"] + 1.0  # "interrupted" later than reached
    save_checkpoint(stop, payload)
    assert main([*RUN, f"restart={start}"]) == 0
    assert stop.exists()  # not passed yet
    shutil.copy(start, stop)
    assert main([*RUN, f"restart={stop}"]) == 0
    assert not stop.exists()
    assert "removed " + str(stop) in (run / "torchsph.log").read_text()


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
