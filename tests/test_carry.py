"""A DMControl pixel run's replay buffer carried without its frames (tdmpc2.carry): packed, its obs.bin left
behind, rendered again bit for bit, and a run resumed from it trains on."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from tdmpc2 import carry
from tdmpc2.cli import main
from tdmpc2.config import ConfigError, parse_overrides
from tdmpc2.trainer import OnlineTrainer

from .conftest import tiny_overrides

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def pixel_args(run, **extra) -> list[str]:
    # render=fast: the same code path as the reference renders, several times cheaper on a CPU renderer
    base = dict(num_channels=1, latent_dim=16, obs="rgb", render="fast", task="cartpole-swingup",
                save_buffer="true", eval_freq=100000, eval_episodes=0, final_eval_episodes=0, work_dir=run)
    base.update(extra)
    return tiny_overrides(**base)


@pytest.fixture(scope="module")
def pixel_run(tmp_path_factory):
    """A stopped obs=rgb run: one whole episode and a few steps of the next (stored cut short), random actions."""
    run = tmp_path_factory.mktemp("carry") / "run"
    trainer = OnlineTrainer(parse_overrides(pixel_args(run, steps=600, seed_steps=700)))
    calls, step = [0], trainer.envs.step

    def stepping(actions):  # a stop (as by Ctrl-C) in the fifth step of the second episode
        calls[0] += 1
        if calls[0] == 505:
            trainer.stop.request("test")
        return step(actions)

    trainer.envs.step = stepping
    trainer.train()
    store = run / "buffer"
    assert (store / "obs.bin").is_file() and sorted(trainer.buffer._lens.tolist()) == [6, 501]
    return run, (store / "obs.bin").read_bytes()


def test_stored_episodes_are_runs_of_equal_ids():
    ids = np.array([3, 3, 1, 1, 1, 2, 2, 0, 0])  # id + 1 per row; 0 never written
    assert carry.stored_episodes(ids) == [(2, 0, 2), (0, 2, 3), (1, 5, 2)]
    assert carry.stored_episodes(np.zeros(4, np.int64)) == []


@pytest.mark.slow
def test_pack_unpack_gives_the_same_frames_and_a_resumed_run_trains(pixel_run, tmp_path):
    run, frames = pixel_run
    run = shutil.copytree(run, tmp_path / "run")  # this test changes the folder: its own copy
    store = run / "buffer"
    assert main(["buffer", "pack", str(run)]) == 0
    doc = json.loads((store / carry.FRAMES_FILE).read_text())
    assert [e["rows"] for e in doc["episodes"]] == [501, 6] and doc["env_seeds"] == [1] and not doc["not_carried"]
    assert carry.pack(run)[0].replayed == 0  # incremental: nothing new to replay

    # Left behind; a resume finds no obs.bin and renders it by itself, bit for bit (the never-written rows too),
    # then trains on the buffer: updates change the weights.
    (store / "obs.bin").unlink()
    assert carry.needs_unpack(store)
    trainer = OnlineTrainer(parse_overrides(pixel_args(run, steps=512, seed_steps=20, resume="true")))
    assert (store / "obs.bin").read_bytes() == frames
    before = {k: v.clone() for k, v in trainer.agent.model.state_dict().items()}
    result = trainer.train()
    assert result.num_updates > 0
    after = result.agent.model.state_dict()
    assert not torch.equal(before["encoder.2.weight"], after["encoder.2.weight"])


@pytest.mark.slow
def test_unpack_refuses_frames_that_do_not_match(pixel_run, tmp_path):
    """Actions changed after packing: the re-rendered frames differ from the packed hashes, an error names the
    episode and no obs.bin is written; a resume says what to do instead of training on other frames."""
    run, _ = pixel_run
    run = shutil.copytree(run, tmp_path / "run")
    store = run / "buffer"
    carry.pack(run)
    actions = np.memmap(store / "action.bin", dtype=np.float32, mode="r+")
    actions[10] = -actions[10] if actions[10] else 0.5
    actions.flush()
    (store / "obs.bin").unlink()
    with pytest.raises(carry.CarryError, match=r"episode 0 re-rendered .* does not match"):
        carry.unpack(run)
    assert not (store / "obs.bin").exists() and not (store / "obs.bin.tmp").exists()
    with pytest.raises(ConfigError, match=r"restore obs\.bin, or start the run again"):
        OnlineTrainer(parse_overrides(pixel_args(run, steps=520, resume="true")))


def test_buffer_command_refuses_state_runs_and_bad_usage(tmp_path, capsys):
    run = tmp_path / "run"
    store = run / "buffer"
    store.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"task": "cartpole-swingup", "obs": "state", "seed": 1}))
    meta = {"capacity": 4, "fields": {"obs": ["float32", [5]], "action": ["float32", [1]]}}
    (store / "store.json").write_text(json.dumps(meta))
    assert main(["buffer", "pack", str(run)]) == 2
    assert "only obs=rgb buffers are carried" in capsys.readouterr().err
    assert main(["buffer", "pack"]) == 2
    assert "tdmpc2 buffer pack RUN_DIR" in capsys.readouterr().err
    assert main(["buffer", "pack", str(tmp_path / "nothing")]) == 2
    assert "no config.json" in capsys.readouterr().err


@pytest.mark.slow
def test_an_episode_whose_start_was_overwritten_is_left_out(pixel_run, tmp_path):
    """A full buffer wraps and a newer episode overwrites the first rows of the oldest: that one has lost its reset
    frame and cannot be replayed, so it is not carried (and the resumed run drops it, as any overwritten episode);
    the newer one is."""
    run, _ = pixel_run
    run = shutil.copytree(run, tmp_path / "run")
    store = run / "buffer"
    meta = json.loads((store / "store.json").read_text())
    rows = {k: np.memmap(store / f"{k}.bin", dtype=np.dtype(d), mode="r+", shape=(meta["capacity"], *shape))
            for k, (d, shape) in meta["fields"].items()}
    # Episode 1 (rows 501..506, the second reset) written again at rows 0..5, as a wrapped buffer writes it.
    for v in rows.values():
        v[0:6] = v[501:507]
    rows["row_episode"][501:507] = 0
    for v in rows.values():
        v.flush()
    carried_frames = np.array(rows["obs"][0:6])
    del rows
    (report,) = carry.pack(run)
    assert (report.episodes, report.not_carried) == (1, 1)
    doc = json.loads((store / carry.FRAMES_FILE).read_text())
    assert [(e["id"], e["start"], e["rows"], e["reset"]) for e in doc["episodes"]] == [(1, 0, 6, 1)]
    assert doc["not_carried"] == [{"id": 0, "start": 6, "rows": 495}]
    (store / "obs.bin").unlink()
    carry.unpack(run)
    obs = np.memmap(store / "obs.bin", dtype=np.uint8, mode="r", shape=(meta["capacity"], 3, 64, 64))
    assert np.array_equal(obs[0:6], carried_frames)
    assert not np.fromfile(store / "row_episode.bin", dtype=np.int64)[6:501].any()  # dropped on resume
