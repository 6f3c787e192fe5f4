"""What a user sees while a run goes: evaluation videos (mp4, TensorBoard), progress lines with ETA for
``tdmpc2 evaluate`` and dataset loading, the first-compile note, and the evaluation table's columns."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco: headless rendering

import re
from pathlib import Path

import imageio.v2 as imageio
import pytest

from tdmpc2 import logger as logger_mod
from tdmpc2.cli import main
from tdmpc2.config import parse_overrides
from tdmpc2.logger import CountProgress, Logger
from tdmpc2.offline import OfflineTrainer
from tdmpc2.trainer import OnlineTrainer

from .conftest import tiny_overrides
from .test_multitask import _offline_args, dataset  # noqa: F401  (the module's fake mt30 dataset fixture)

# 384x384 frames at the reference's render quality take ~75 ms each on a CPU renderer; the tests only need frames.
SMALL_FRAMES = 48


def _mp4_frames(path: Path) -> list:
    return imageio.mimread(path, memtest=False)


@pytest.fixture(scope="module")
def video_run(tmp_path_factory):
    """10 agent steps on cartpole-balance with save_video and TensorBoard: one evaluation (step 0), one episode."""
    work = tmp_path_factory.mktemp("video")
    cfg = parse_overrides([*tiny_overrides(), "task=cartpole-balance", "steps=10", "seed_steps=10",
                           "eval_freq=1000", "eval_episodes=1", "save_video=true", "tensorboard=true",
                           f"work_dir={work}"])
    trainer = OnlineTrainer(cfg)
    trainer.eval_env.unwrapped.render_size = SMALL_FRAMES
    trainer.train()
    return work


@pytest.mark.slow
def test_training_with_save_video_writes_an_mp4_per_evaluation(video_run):
    videos = sorted((video_run / "videos").glob("*.mp4"))
    assert [v.name for v in videos] == ["eval_0.mp4"]
    frames = _mp4_frames(videos[0])
    assert len(frames) == 500  # the whole first evaluation episode (500 agent steps)
    assert frames[0].shape[:2] == (SMALL_FRAMES, SMALL_FRAMES)


@pytest.mark.slow
def test_training_video_goes_to_tensorboard(video_run):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(video_run / "tb"), size_guidance={"images": 0})
    events.Reload()
    assert "eval/video" in events.Tags()["images"]
    (image,) = events.Images("eval/video")
    assert image.step == 0 and image.encoded_image_string[:6] == b"GIF89a"
    assert (image.width, image.height) == (SMALL_FRAMES // 2, SMALL_FRAMES // 2)


@pytest.mark.slow
def test_offline_training_with_save_video_writes_an_mp4(dataset, tmp_path):  # noqa: F811
    trainer = OfflineTrainer(parse_overrides(_offline_args(dataset, tmp_path, steps=5, save_video="true")))
    trainer.env.env("cartpole-balance").unwrapped.render_size = SMALL_FRAMES
    trainer.train()
    videos = sorted((tmp_path / "videos").glob("*.mp4"))
    assert [v.name for v in videos] == ["eval_0_cartpole-balance.mp4"]
    assert len(_mp4_frames(videos[0])) == 500


@pytest.mark.slow
def test_evaluate_prints_a_progress_line_per_episode(video_run, capsys):
    # save_video=false: the run recorded videos, which evaluate would render at full size (not what is tested)
    code = main(["evaluate", f"checkpoint={video_run / 'models' / 'final.pt'}", "eval_episodes=2",
                 "progress=true", "save_video=false"])
    err = capsys.readouterr().err
    assert code == 0
    lines = [line for line in err.splitlines() if line.startswith("eval episode")]
    assert len(lines) == 2
    assert re.match(r"eval episode 1/2 \| return \d+\.\d \| length 500 \| \d+ s \| ETA \d\d:\d\d:\d\d$", lines[0])
    assert lines[1].startswith("eval episode 2/2") and lines[1].endswith("ETA 00:00:00")
    assert "success" not in lines[0]  # DMControl reports no success


@pytest.mark.slow
def test_dataset_loading_prints_progress(dataset, tmp_path, capsys):  # noqa: F811
    OfflineTrainer(parse_overrides(_offline_args(dataset, tmp_path, progress="true")))
    err = capsys.readouterr().err
    assert "loading dataset chunk 0/1 | 1 files in" in err
    assert re.search(r"loading dataset chunk 1/1 \| chunk_0\.pt: 4 rows, [\d.]+ GiB so far \| \d+ s \| ETA", err)


def test_count_progress_eta_and_quiet_mode(capsys):
    p = CountProgress(4, "item", enabled=False)
    line = p.update(2, "detail")
    assert line.startswith("item 2/4 | detail | ") and "ETA" in line
    assert capsys.readouterr().err == ""


def test_first_compiled_call_is_announced_once(monkeypatch, capsys):
    """The note comes before the first compiled call (here the planner, as in an evaluation at step 0)."""
    import torch

    from tdmpc2.agent import TDMPC2
    from tdmpc2.envs import make_env

    monkeypatch.setattr(logger_mod, "_NOTED", set())
    cfg = parse_overrides([*tiny_overrides(), "task=cartpole-balance", "compile=true", "fused_kernels=false"])
    _, spec = make_env(cfg)
    agent = TDMPC2(cfg, spec)
    calls = []
    agent._plan_fn = lambda *a: calls.append(capsys.readouterr().err) or agent.planner.plan(*a)  # eager stand-in
    obs = torch.zeros(1, *spec.obs_shape)
    agent.act(obs, t0=True, eval_mode=True)
    agent.act(obs, t0=False, eval_mode=True)
    assert "compiling the planner and update, about 1-3 minutes the first time, cached afterwards" in calls[0]
    assert calls[1] == ""  # once
    agent2 = TDMPC2(cfg, spec)
    agent2._plan_fn = agent2.planner.plan
    agent2.act(obs, t0=True, eval_mode=True)
    assert "compiling" not in capsys.readouterr().err  # once per process


@pytest.mark.parametrize("has_success", [False, True])
def test_eval_table_shows_success_only_where_the_domain_reports_it(has_success, tmp_path, capsys):
    cfg = parse_overrides(["save_csv=false", "progress=false"])
    log = Logger(cfg, tmp_path, total_steps=100, action_repeat=2, has_success=has_success)
    log.log_eval({"agent_step": 10, "episode": 1, "episode_reward": 5.0, "episode_success": 1.0,
                  "episode_length": 10, "elapsed_time": 1.0})
    log.close()
    header = capsys.readouterr().out.splitlines()[0]
    assert ("success" in header) == has_success and "reward" in header


@pytest.mark.slow
def test_trainer_tells_the_logger_whether_the_domain_reports_success(video_run, capsys):
    cfg = parse_overrides([*tiny_overrides(), "task=cartpole-balance", "steps=10", "eval_freq=1000",
                           f"work_dir={video_run / 'unused'}"])
    assert OnlineTrainer(cfg).logger.has_success is False


class _FakeRun:
    def __init__(self) -> None:
        self.logged: list[tuple[dict, int]] = []
        self.finished = False

    def log(self, metrics: dict, step: int) -> None:
        self.logged.append((metrics, step))

    def finish(self) -> None:
        self.finished = True


@pytest.mark.parametrize("task", ["cartpole-swingup", "set:cartpole-swingup,reacher-easy",
                                  "set:" + ",".join(["cartpole-swingup", "cartpole-balance", "reacher-easy",
                                                     "reacher-hard", "finger-spin", "cup-catch", "walker-run"])])
def test_wandb_names_stay_within_its_limits(task, tmp_path, monkeypatch):
    """W&B refuses tags over 64 characters: a listed task set is named by its short folder name."""
    import sys
    import types

    calls: list[dict] = []
    run = _FakeRun()

    def init(**kwargs):
        calls.append(kwargs)
        return run

    monkeypatch.setitem(sys.modules, "wandb", types.SimpleNamespace(init=init))
    cfg = parse_overrides([f"task={task}", "save_csv=false", "progress=false", "wandb_project=p", "seed=3"])
    log = Logger(cfg, tmp_path, total_steps=100, action_repeat=2)
    log.log("train", {"loss": 1.5}, 7)
    log.close()
    (kw,) = calls
    assert all(len(t) <= 64 for t in kw["tags"]) and len(kw["group"]) <= 128
    assert kw["tags"][1:] == ["default", "seed:3"] and kw["group"].endswith("-default")
    if task.startswith("set:"):
        assert ":" not in kw["group"] and kw["config"]["task"] == task  # the full list stays in the config
    else:
        assert kw["group"] == "cartpole-swingup-default" and kw["tags"][0] == task
    assert run.logged == [({"train/loss": 1.5}, 7)] and run.finished
