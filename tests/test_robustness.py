"""Nothing lost: stopping is an event (SIGINT/SIGTERM stop at a safe point with a consistent checkpoint,
exit 0; a second signal stops at once), resume is exact with the on-disk buffer, old checkpoints still resume,
non-finite numbers are caught at the environment's edge and in updates, checkpoints survive failed writes and
corrupt files.

Most runs use real DMControl cartpole-balance behind a 40-step time limit (``cartpole-short``), so episodes end
often and a run of a few hundred agent steps has several episode boundaries, evaluations and checkpoints.
"""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import torch

from tdmpc2 import checkpoint as ckpt_io
from tdmpc2.config import parse_overrides
from tdmpc2.envs import register
from tdmpc2.envs import registry as envs_registry
from tdmpc2.runs import NonFiniteError
from tdmpc2.trainer import OnlineTrainer

from .conftest import tiny_overrides

# Every test here is a training run (interrupts, resumes, non-finite numbers in a live run).
pytestmark = pytest.mark.slow

SHORT = "cartpole-short"
NAN_TASK = "cartpole-nan"
# (kind, episode, step): the NaN env returns a non-finite `kind` at that step (1-based) of that episode (1-based).
NAN_AT: dict[str, tuple[str, int, int]] = {}


def make_short(seed: int = 0):
    from tdmpc2.envs.dmcontrol import DMControlEnv

    return DMControlEnv("cartpole-balance", seed)


class NanCartpole:
    """cartpole-balance that returns NaN once, where NAN_AT says (a user's env with a bug)."""

    def __new__(cls, seed: int = 0):
        import gymnasium as gym

        class _Env(gym.Wrapper):
            def reset(self, **kw):
                self.episode = getattr(self, "episode", 0) + 1
                self.t = 0
                return self.env.reset(**kw)

            def step(self, action):
                obs, reward, terminated, truncated, info = self.env.step(action)
                self.t += 1
                kind, ep, t = NAN_AT.get("spec", ("", 0, 0))
                if (self.episode, self.t) == (ep, t):
                    if kind == "observation":
                        obs = obs.copy()
                        obs[1] = np.nan
                    else:
                        reward = float("inf")
                return obs, reward, terminated, truncated, info

        return _Env(make_short(seed))


@pytest.fixture(scope="module", autouse=True)
def _tasks():
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(envs_registry, "CUSTOM", dict(envs_registry.CUSTOM))
        register(SHORT, make_short, max_episode_steps=40)
        register(NAN_TASK, NanCartpole, max_episode_steps=40)
        yield


RUN = [f"task={SHORT}", "steps=200", "seed_steps=60", "eval_freq=100", "eval_episodes=1", "checkpoint_freq=80"]


def trainer_for(work: Path, *extra: str, **tiny) -> OnlineTrainer:
    return OnlineTrainer(parse_overrides([*tiny_overrides(**tiny), *RUN, *extra, f"work_dir={work}"]))


def rows(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def stored_transitions(buffer) -> int:
    return sum(len(ep["reward"]) - 1 for ep in buffer.episodes())


def assert_consistent(ckpt: dict) -> None:
    """A checkpoint whose counters match its state: every agent step is in the buffer and owns its updates, and
    no update is half-applied (world-model and policy optimizers took the same number of steps)."""
    t = ckpt["trainer"]
    lens = ckpt["buffer"]["lens"]
    assert int(sum(lens - 1)) == t["step"] - t["unstored_steps"]
    optim = {k: int(v["step"]) for k, v in ckpt["agent"]["optim"]["state"].items()}
    pi = {k: int(v["step"]) for k, v in ckpt["agent"]["pi_optim"]["state"].items()}
    assert set(optim.values()) <= {t["num_updates"]} and set(pi.values()) <= {t["num_updates"]}


def assert_evals_once(work: Path, steps: int = 200, freq: int = 100) -> None:
    """Every eval_freq multiple evaluated exactly once (at the first episode boundary at or after it), the last
    at ``steps``."""
    evals = [int(r["agent_step"]) for r in rows(work / "eval.csv")]
    assert [s // freq for s in evals] == list(range(steps // freq + 1)) and evals[-1] == steps


def short_factory(seed: int = 0):
    """cartpole-balance with a 40-step time limit, as a ``task=module:factory`` for subprocess runs."""
    from gymnasium.wrappers import TimeLimit

    return TimeLimit(make_short(seed), max_episode_steps=40)


def signal_at_call(obj, name: str, call: int, signum: int = signal.SIGTERM, times: int = 1, mid: bool = True):
    """Wrap ``obj.name`` so that its ``call``-th call sends ``signum`` to this process (``times`` times) while it
    runs (``mid``: from a thread, while the wrapped function computes; else just before)."""
    fn, count = getattr(obj, name), [0]

    def wrapped(*args, **kwargs):
        count[0] += 1
        if count[0] == call:
            if mid:
                # Delivered while the wrapped (possibly compiled) call runs; Python handles it at the next bytecode.
                timers = [threading.Timer(0.001 * (k + 1), os.kill, (os.getpid(), signum)) for k in range(times)]
                for timer in timers:
                    timer.start()
                out = fn(*args, **kwargs)
                for timer in timers:
                    timer.join()
                return out
            for _ in range(times):
                os.kill(os.getpid(), signum)
        return fn(*args, **kwargs)

    setattr(obj, name, wrapped)
    return count


# -- stopping ----------------------------------------------------------------------------------------------------
def test_sigterm_during_an_update_stops_at_the_next_safe_point_and_resumes(tmp_path, capsys):
    """SIGTERM in the 30th pretraining update: that update completes, the loop stops, the checkpoint owes the
    other 30 pretraining updates (pending_updates) and stores the episode in progress; the resumed run does them
    first and ends with the same counts and evaluations as an uninterrupted run."""
    first = trainer_for(tmp_path)
    initial = {k: v.clone() for k, v in first.agent.model.state_dict().items()}
    signal_at_call(first.agent, "update", 30)
    result = first.train()
    assert result.interrupted and not result.forced
    assert "stopped (SIGTERM) at agent step 61" in capsys.readouterr().out
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL  # the handlers are put back
    ckpt = ckpt_io.load_file(tmp_path / "models" / "checkpoint.pt")
    t = ckpt["trainer"]
    assert (t["step"], t["num_updates"], t["pending_updates"]) == (61, 30, 30)
    assert_consistent(ckpt)
    # the episode in progress (21 of its 40 steps) is stored with the weight of its share of a whole one
    assert ckpt["buffer"]["lens"].tolist() == [41, 22] and ckpt["buffer"]["weights"].tolist() == [1.0, 21 / 40]
    second = trainer_for(tmp_path, "resume=true")
    result = second.train()
    assert not result.interrupted and result.step == 200 and result.num_updates == 200
    assert_evals_once(tmp_path)
    final = second.agent.model.state_dict()
    assert not torch.equal(initial["encoder.0.weight"], final["encoder.0.weight"])
    assert not torch.equal(initial["pi_net.2.weight"], final["pi_net.2.weight"])


def test_resuming_a_checkpoint_without_weights_finds_the_episodes_stops_cut_short(tmp_path, capsys):
    """Checkpoints of earlier versions recorded no sampling weights: on resume, a stored episode shorter than the
    task's episodes that did not end terminated gets the weight a stop gives it now."""
    first = trainer_for(tmp_path)
    signal_at_call(first.agent, "update", 30)
    first.train()  # stops at agent step 61: episodes of 40 and 21 steps
    path = tmp_path / "models" / "checkpoint.pt"
    ckpt = ckpt_io.load_file(path)
    del ckpt["buffer"]["weights"]
    del first
    ckpt_io.previous_path(path).unlink(missing_ok=True)
    torch.save(ckpt, path)
    capsys.readouterr()
    second = trainer_for(tmp_path, "resume=true")
    assert second.buffer._weights.tolist() == [1.0, 21 / 40]
    assert "1 stored episode(s) cut short by earlier stops are now drawn by their length" in capsys.readouterr().out


def test_stop_during_evaluation_redoes_it_on_resume(tmp_path):
    """SIGINT while the evaluation due at agent step 100 (run at the boundary at 120) plans: the evaluation is
    abandoned at its next agent step and not recorded, the checkpoint is consistent and holds the random states of
    before the evaluation; the resumed run evaluates it once and ends exactly as an uninterrupted run."""
    trainer = trainer_for(tmp_path / "part")
    calls = [0]
    step = trainer.eval_env.step

    def eval_step(action):
        calls[0] += 1
        if calls[0] == 40 + 5:  # the second evaluation, 5 steps in
            os.kill(os.getpid(), signal.SIGINT)
        return step(action)

    trainer.eval_env.step = eval_step
    assert trainer.train().interrupted
    assert calls[0] == 40 + 5  # the first evaluation's episode, then 5 steps of the second: abandoned
    ckpt = ckpt_io.load_file(tmp_path / "part" / "models" / "checkpoint.pt")
    assert_consistent(ckpt)
    assert [e["agent_step"] for e in ckpt["trainer"]["evals"]] == [0]
    assert ckpt["trainer"]["step"] == 120
    rest = trainer_for(tmp_path / "part", "resume=true")
    assert rest.train().num_updates == 200
    assert [int(r["agent_step"]) for r in rows(tmp_path / "part" / "eval.csv")] == [0, 120, 200]
    whole = trainer_for(tmp_path / "whole")
    whole.train()
    for k, v in whole.agent.model.state_dict().items():
        assert torch.equal(v, rest.agent.model.state_dict()[k]), k
    ev_a = [(int(r["agent_step"]), r["episode_reward"]) for r in rows(tmp_path / "whole" / "eval.csv")]
    ev_b = [(int(r["agent_step"]), r["episode_reward"]) for r in rows(tmp_path / "part" / "eval.csv")]
    assert ev_a == ev_b


def test_stop_during_evaluation_keeps_its_finished_episodes(tmp_path):
    """eval_episodes=3, SIGINT 5 steps into the second episode of the evaluation at the boundary at 120: the
    checkpoint keeps the first episode (eval_progress) and the random states after it; the resumed run plays only
    the two episodes left (then the final evaluation's three) and ends exactly as an uninterrupted run."""
    trainer = trainer_for(tmp_path / "part", "eval_episodes=3")
    calls, armed = [0], [True]
    step = trainer.eval_env.step

    def eval_step(action):
        calls[0] += 1
        if armed[0] and calls[0] == 3 * 40 + 40 + 5:
            armed[0] = False
            os.kill(os.getpid(), signal.SIGINT)
        return step(action)

    trainer.eval_env.step = eval_step
    assert trainer.train().interrupted
    ckpt = ckpt_io.load_file(tmp_path / "part" / "models" / "checkpoint.pt")
    assert_consistent(ckpt)
    t = ckpt["trainer"]
    assert t["step"] == 120 and [e["agent_step"] for e in t["evals"]] == [0]
    assert t["eval_progress"]["agent_step"] == 120 and len(t["eval_progress"]["episodes"]) == 1
    rest = trainer_for(tmp_path / "part", "eval_episodes=3", "resume=true")
    calls[0] = 0
    step = rest.eval_env.step
    rest.eval_env.step = eval_step
    assert rest.train().num_updates == 200
    assert calls[0] == 2 * 40 + 3 * 40  # the two episodes left at 120, then the final evaluation
    assert ckpt_io.load_file(tmp_path / "part" / "models" / "checkpoint.pt")["trainer"]["eval_progress"] is None
    whole = trainer_for(tmp_path / "whole", "eval_episodes=3")
    whole.train()
    for k, v in whole.agent.model.state_dict().items():
        assert torch.equal(v, rest.agent.model.state_dict()[k]), k
    ev_a = [(int(r["agent_step"]), r["episode_reward"]) for r in rows(tmp_path / "whole" / "eval.csv")]
    ev_b = [(int(r["agent_step"]), r["episode_reward"]) for r in rows(tmp_path / "part" / "eval.csv")]
    assert ev_a == ev_b and [s for s, _ in ev_b] == [0, 120, 200]


def test_an_evaluation_row_of_a_lost_process_is_not_kept_twice(tmp_path):
    """A stop at agent step 120 checkpoints before the evaluation due there; a process that resumed, evaluated at
    120 and was killed before its next checkpoint left that row in eval.csv. The next resume drops it (the
    checkpoint does not record it) and evaluates 120 once: one row per evaluation."""
    trainer = trainer_for(tmp_path)
    calls = [0]
    step = trainer.eval_env.step

    def eval_step(action):
        calls[0] += 1
        if calls[0] == 40 + 5:  # the evaluation due at 100, run at the episode boundary at 120
            os.kill(os.getpid(), signal.SIGINT)
        return step(action)

    trainer.eval_env.step = eval_step
    assert trainer.train().interrupted
    assert ckpt_io.load_file(tmp_path / "models" / "checkpoint.pt")["trainer"]["step"] == 120
    lost = dict(rows(tmp_path / "eval.csv")[0], step="240", agent_step="120", episode_reward="-12345")
    with open(tmp_path / "eval.csv", "a", newline="") as f:
        csv.DictWriter(f, fieldnames=list(lost)).writerow(lost)
    trainer_for(tmp_path, "resume=true").train()
    evals = rows(tmp_path / "eval.csv")
    assert [int(r["agent_step"]) for r in evals] == [0, 120, 200]
    assert "-12345" not in [r["episode_reward"] for r in evals]


def test_second_signal_stops_at_once_without_saving(tmp_path):
    """Two SIGINTs inside one update: KeyboardInterrupt at once, nothing written at that moment (the last
    periodic checkpoint, at agent step 80, stays)."""
    trainer = trainer_for(tmp_path)
    signal_at_call(trainer.agent, "update", 60 + 30, signum=signal.SIGINT, times=2, mid=False)
    result = trainer.train()
    assert result.interrupted and result.forced
    ckpt = ckpt_io.load_file(tmp_path / "models" / "checkpoint.pt")
    assert ckpt["trainer"]["step"] == 80 and not (tmp_path / "models" / "final.pt").exists()


def test_sigterm_exits_0_with_the_resume_line_and_resumes(tmp_path):
    """The command line: SIGTERM during training ends with exit code 0 and one line saying how to resume; the
    same command + resume=true completes the run with every evaluation once."""
    cmd = [sys.executable, "-m", "tdmpc2", "train", *tiny_overrides(), *RUN,
           "task=tests.test_robustness:short_factory", f"work_dir={tmp_path}"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.Popen(cmd, env=env, cwd=root, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = tmp_path / "train.csv"
    # Stop once the second episode is logged (updates run from agent step 60): an event, not a time. The timer only
    # keeps a hung run from hanging the test suite.
    guard = threading.Timer(1800, proc.kill)
    guard.start()
    try:
        while proc.poll() is None and not (log.is_file() and len(rows(log)) >= 2):
            threading.Event().wait(0.1)
    finally:
        guard.cancel()
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err[-2000:]
    assert "rerun the same command with resume=true" in out
    ckpt = ckpt_io.load_file(tmp_path / "models" / "checkpoint.pt")
    assert_consistent(ckpt)
    assert ckpt["trainer"]["step"] < 200, "the run ended before the signal"
    done = subprocess.run([*cmd, "resume=true"], env=env, cwd=root, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert_evals_once(tmp_path)
    final = ckpt_io.load_file(tmp_path / "models" / "final.pt")["trainer"]
    assert final["num_updates"] == 200
    assert not list((tmp_path / "models").glob(".*.tmp"))


# -- exact resume --------------------------------------------------------------------------------------------
def _stop_at_episode_end(trainer: OnlineTrainer, step_number: int) -> None:
    """Request a stop in the env step that is agent step ``step_number`` (an episode's last)."""
    calls, step = [0], trainer.envs.step

    def stepping(actions):
        calls[0] += 1
        if calls[0] == step_number + 1:
            trainer.stop.request("test")
        return step(actions)

    trainer.envs.step = stepping


def test_resume_is_exact_on_the_float32_eager_path(tmp_path):
    """A run stopped at an episode boundary (after the seed phase) and resumed takes the same actions and updates
    as an uninterrupted run of the same seed: identical buffer, weights, optimizer state and evaluations."""
    whole = trainer_for(tmp_path / "whole")
    whole.train()
    part = trainer_for(tmp_path / "part")
    _stop_at_episode_end(part, 119)  # agent step 119 ends the third episode (steps 80..119)
    assert part.train().interrupted
    assert ckpt_io.load_file(tmp_path / "part" / "models" / "checkpoint.pt")["trainer"]["step"] == 120
    rest = trainer_for(tmp_path / "part", "resume=true")
    rest.train()
    a, b = whole.buffer.episodes(), rest.buffer.episodes()
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        for k in x:
            torch.testing.assert_close(x[k], y[k], rtol=0, atol=0, equal_nan=True)
    for k, v in whole.agent.model.state_dict().items():
        assert torch.equal(v, rest.agent.model.state_dict()[k]), k
    assert torch.equal(whole.agent.scale.value, rest.agent.scale.value)
    ev_a = [(int(r["agent_step"]), r["episode_reward"]) for r in rows(tmp_path / "whole" / "eval.csv")]
    ev_b = [(int(r["agent_step"]), r["episode_reward"]) for r in rows(tmp_path / "part" / "eval.csv")]
    assert ev_a == ev_b


def test_checkpoint_of_the_previous_format_resumes(tmp_path, capsys):
    """A checkpoint written before the on-disk buffer (the rows inside the file, ``save_buffer=true``, without
    the new trainer keys) resumes with the same command: its buffer is loaded (into the store) and the run ends
    with the right counts."""
    first = trainer_for(tmp_path)
    _stop_at_episode_end(first, 119)
    first.train()
    path = tmp_path / "models" / "checkpoint.pt"
    ckpt = ckpt_io.load_file(path)
    buf = ckpt["buffer"]
    used = int(buf["starts"].max() + buf["lens"][buf["starts"].argmax()])
    buf["data"] = {k: v[:used].clone() for k, v in first.buffer._data.items()}
    del buf["store"]
    for key in ("pending_updates", "env_resets", "action_rng"):
        del ckpt["trainer"][key]
    del buf["weights"]
    ckpt["config"] = {k: v for k, v in ckpt["config"].items() if k != "nonfinite"}
    ckpt["config"]["save_buffer"] = True
    stored = len(first.buffer.episodes())
    del first
    import shutil

    shutil.rmtree(tmp_path / "buffer")
    ckpt_io.previous_path(path).unlink()
    torch.save(ckpt, path)
    second = trainer_for(tmp_path, "resume=true", "save_buffer=true")
    assert second.buffer.num_stored_episodes == stored
    result = second.train()
    assert result.step == 200 and result.num_updates == 200
    assert f"{stored} stored episodes" in capsys.readouterr().out
    new = ckpt_io.load_file(path)
    assert new["buffer"]["data"] is None and (tmp_path / "buffer" / "obs.bin").is_file()


def test_save_buffer_false_warns_at_resume(tmp_path, capsys):
    trainer = trainer_for(tmp_path, "save_buffer=false")
    _stop_at_episode_end(trainer, 119)
    trainer.train()
    assert not (tmp_path / "buffer").exists()
    resumed = trainer_for(tmp_path, "save_buffer=false", "resume=true")
    assert "learning restarts from an empty buffer" in capsys.readouterr().out
    assert resumed.buffer.num_stored_episodes == 0


# -- non-finite numbers --------------------------------------------------------------------------------------
def test_nonfinite_observation_stops_with_task_episode_and_step(tmp_path):
    NAN_AT["spec"] = ("observation", 2, 7)
    trainer = trainer_for(tmp_path, f"task={NAN_TASK}")
    with pytest.raises(NonFiniteError, match=rf"task {NAN_TASK}: non-finite observation at step 7 of episode 2 "
                                             r"\(agent step 46\).*checkpoint of the state before"):
        trainer.train()
    ckpt = ckpt_io.load_file(tmp_path / "models" / "checkpoint.pt")
    assert ckpt["trainer"]["step"] == 46 and ckpt["trainer"]["num_updates"] == 0
    assert_consistent(ckpt)
    assert np.isfinite(trainer.buffer.episodes()[-1]["obs"].numpy()).all()


def test_nonfinite_reward_skip_episode_drops_it_with_a_warning(tmp_path, capsys):
    NAN_AT["spec"] = ("reward", 3, 5)
    trainer = trainer_for(tmp_path, f"task={NAN_TASK}", "nonfinite=skip_episode")
    initial = {k: v.clone() for k, v in trainer.agent.model.state_dict().items()}
    result = trainer.train()
    assert not result.interrupted and result.num_updates > 0
    assert "non-finite reward at step 5 of episode 3" in capsys.readouterr().out
    for ep in trainer.buffer.episodes():
        assert np.isfinite(ep["reward"][1:].numpy()).all() and np.isfinite(ep["obs"].numpy()).all()
    # Episode 3 (agent steps 80..84) dropped; the env was reset at 85, so 85..124 and 125..164 follow (165..200
    # is in progress at the end, as the last episode of every run).
    assert [len(ep["reward"]) - 1 for ep in trainer.buffer.episodes()] == [40, 40, 40, 40]
    assert trainer.episodes == 4
    assert not torch.equal(initial["encoder.0.weight"], trainer.agent.model.state_dict()["encoder.0.weight"])


def test_nonfinite_update_stops_and_keeps_the_last_good_checkpoint(tmp_path):
    """A NaN weight makes the losses and gradients non-finite; the run stops with a message naming them at the
    next check (an episode end, a checkpoint or a NaN action) and writes nothing after the last good checkpoint."""
    trainer = trainer_for(tmp_path)
    update, count = trainer.agent.update, [0]

    def poisoned(batch):
        count[0] += 1
        if count[0] == 60 + 25:  # after the checkpoint at agent step 80 (60 pretraining updates + 20)
            with torch.no_grad():
                trainer.agent.model.reward[0].weight.fill_(float("nan"))
        return update(batch)

    trainer.agent.update = poisoned
    with pytest.raises(NonFiniteError, match=r"non-finite total_loss.*grad_norm.*without saving.*last good"):
        trainer.train()
    ckpt = ckpt_io.load_file(tmp_path / "models" / "checkpoint.pt")
    assert ckpt["trainer"]["step"] == 80
    assert all(torch.isfinite(v).all() for v in ckpt["agent"]["model"].values() if v.is_floating_point())


# -- checkpoint files ------------------------------------------------------------------------------------------
def test_corrupt_latest_checkpoint_resumes_from_the_previous(tmp_path, capsys):
    """A real run (the file-level behaviour is in test_checkpoint.py): two checkpoints, the latest corrupted ->
    resume from the previous one with a warning."""
    work = tmp_path / "run"
    trainer = trainer_for(work)
    _stop_at_episode_end(trainer, 159)
    trainer.train()  # checkpoints at 80 (periodic) and 160 (stop)
    latest = work / "models" / "checkpoint.pt"
    assert ckpt_io.load_file(ckpt_io.previous_path(latest))["trainer"]["step"] == 80
    latest.write_bytes(latest.read_bytes()[:1000])  # truncated
    resumed = trainer_for(work, "resume=true")
    out = capsys.readouterr().out
    assert "warning: cannot read checkpoint" in out and "resuming from the previous checkpoint" in out
    assert resumed.step == 80
    result = resumed.train()
    assert result.step == 200 and result.num_updates == 200
    assert_evals_once(work)


def test_resume_refuses_architecture_changes_and_logs_other_changes(tmp_path, capsys):
    trainer = trainer_for(tmp_path)
    _stop_at_episode_end(trainer, 79)
    trainer.train()
    with pytest.raises(ckpt_io.CheckpointError, match=r"mlp_dim: checkpoint 32, current 64"):
        trainer_for(tmp_path, "resume=true", mlp_dim=64)
    capsys.readouterr()
    resumed = trainer_for(tmp_path, "resume=true", "steps=240", "eval_freq=120")
    out = capsys.readouterr().out
    assert "settings changed since the checkpoint" in out and "steps: 200 -> 240" in out
    assert "eval_freq: 100 -> 120" in out
    assert resumed.train().num_updates == 240


def test_a_resumed_run_keeps_its_own_learning_settings_unless_the_command_gives_them(tmp_path, capsys):
    """A run started with entropy=reference (the former default) and resumed by a command that does not name
    ``entropy`` keeps its own term (said on stderr), so a changed default cannot switch a run in the middle; a
    command that gives the key again wins; ``train(cfg)`` from Python without ``given`` keeps the record too. Each
    resume trains on (updates ran, weights changed)."""
    from tdmpc2.config import given_keys
    from tdmpc2.train import train

    first = trainer_for(tmp_path, "entropy=reference")
    _stop_at_episode_end(first, 79)
    assert first.train().interrupted
    capsys.readouterr()
    args = [*tiny_overrides(), *RUN, "steps=160", f"work_dir={tmp_path}", "resume=true"]
    before = {k: v.clone() for k, v in first.agent.model.state_dict().items()}
    assert parse_overrides(args).entropy == "paper"  # the default now
    kept = train(parse_overrides(args), given=given_keys(args))
    assert kept.agent.cfg.entropy == "reference"
    assert "resuming with the run's own settings (not given on the command line): entropy=reference" \
        in capsys.readouterr().err
    assert kept.step == 160 and kept.num_updates > first.num_updates
    after = kept.agent.model.state_dict()
    assert any(not torch.equal(before[k], after[k]) for k in before)

    again = [*args[:-2], "steps=200", f"work_dir={tmp_path}", "resume=true", "entropy=squashed"]
    given = train(parse_overrides(again), given=given_keys(again))
    assert given.agent.cfg.entropy == "squashed" and given.num_updates > kept.num_updates
    assert "resuming with the run's own settings" not in capsys.readouterr().err

    # from Python without `given`: the keys left at their defaults are not given, so the record's term is kept
    python_api = train(parse_overrides([*args[:-2], "steps=240", f"work_dir={tmp_path}", "resume=true"]))
    assert python_api.agent.cfg.entropy == "squashed" and python_api.num_updates > given.num_updates
    assert "entropy=squashed" in capsys.readouterr().err


# -- compiled default path --------------------------------------------------------------------------------------
def check_warm_up(agent, calls_made: list[dict]) -> None:
    """Wrap ``agent.warm_up`` (run by the trainer before its loop) to check that it runs every compiled graph and
    leaves no trace: weights, optimizer states, gradients, the running scale, the warm-start means and the torch RNG
    state are as before, the model in eval mode. Appends the compiled calls it made to ``calls_made``."""
    warm_up = agent.warm_up

    def checked(n_envs: int) -> None:
        names = ("_plan_fn", "_model_loss_fn", "_pi_loss_fn")
        originals = {name: getattr(agent, name) for name in names}
        calls = {name: signal_at_call(agent, name, 0) for name in names}  # counting only
        before = {k: v.clone() for k, v in agent.model.state_dict().items()}
        optim = repr(agent.optim.state_dict()), repr(agent.pi_optim.state_dict())
        scale, mean, rng = agent.scale.value.clone(), agent.plan_mean.clone(), torch.get_rng_state()
        warm_up(n_envs)
        for name, fn in originals.items():
            setattr(agent, name, fn)
        calls_made.append({k: c[0] for k, c in calls.items()})
        for k, v in agent.model.state_dict().items():
            assert torch.equal(v, before[k]), k
        assert all(p.grad is None for p in agent.model.parameters())
        assert (repr(agent.optim.state_dict()), repr(agent.pi_optim.state_dict())) == optim
        assert torch.equal(agent.scale.value, scale) and torch.equal(agent.plan_mean, mean)
        assert torch.equal(torch.get_rng_state(), rng)
        assert not agent.model.training

    agent.warm_up = checked


def test_signals_on_the_compiled_default_path(tmp_path):
    """compile / dtype / fused_kernels at their defaults (compiled planner and losses, our C++ kernels where they
    build): SIGTERM while the compiled planner runs, SIGINT inside a compiled update, SIGTERM during an evaluation
    and during a checkpoint write each stop at the next safe point with a consistent checkpoint and no exception;
    the run then resumes to the end."""
    fast = dict(compile="auto", dtype="auto")
    path = tmp_path / "models" / "checkpoint.pt"

    def run(hook, *extra):
        trainer = trainer_for(tmp_path, *extra, **fast)
        hook(trainer)
        result = trainer.train()
        return trainer, result

    def once(fn):
        """Send SIGTERM to this process the first time, then call fn (the second signal would stop at once)."""
        sent = [False]

        def wrapped(*args, **kwargs):
            if not sent[0]:
                sent[0] = True
                os.kill(os.getpid(), signal.SIGTERM)
            return fn(*args, **kwargs)

        return wrapped

    # During planning: the 5th training planning call (agent step 65; the warm-up before the loop made 3, the
    # evaluation at step 0 40), from a thread while the compiled graph runs.
    warmed: list[dict] = []
    _, result = run(lambda t: (check_warm_up(t.agent, warmed),
                               signal_at_call(t.agent, "_plan_fn", 3 + 40 + 5, signal.SIGTERM)))
    assert warmed == [{"_plan_fn": 3, "_model_loss_fn": 1, "_pi_loss_fn": 1}]
    assert result.interrupted and not result.forced and result.step == 66
    assert_consistent(ckpt_io.load_file(path))
    # During an update (inside the compiled world-model loss): the 10th update after the resume (after the
    # warm-up's call).
    _, result = run(lambda t: signal_at_call(t.agent, "_model_loss_fn", 1 + 10, signal.SIGINT), "resume=true")
    assert result.interrupted and not result.forced and result.num_updates == 66 + 9
    assert_consistent(ckpt_io.load_file(path))

    # During the evaluation at the next episode boundary (the eval_freq multiple 100), in its first of 2 episodes.
    def in_eval(t):
        t.eval_env.step = once(t.eval_env.step)

    trainer, result = run(in_eval, "resume=true", "eval_episodes=2")
    assert result.interrupted and not result.forced
    assert [e["agent_step"] for e in trainer.evals] == [0]  # cut short: not recorded, runs again on resume
    assert_consistent(ckpt_io.load_file(path))

    # During a checkpoint write (the first, periodic, with checkpoint_freq=40).
    def in_write(t):
        t._patch = pytest.MonkeyPatch()
        t._patch.setattr(torch, "save", once(torch.save))

    trainer, result = run(in_write, "resume=true", "checkpoint_freq=40")
    trainer._patch.undo()
    assert result.interrupted and not result.forced
    assert_consistent(ckpt_io.load_file(path))
    # And to the end.
    trainer, result = run(lambda t: None, "resume=true", "checkpoint_freq=40")
    assert result.step == 200 and result.num_updates == 200 and not result.interrupted
    assert_evals_once(tmp_path)
    assert trainer.agent.cfg.compile


def test_evaluate_command_stops_between_episodes(tmp_path, monkeypatch, capsys):
    """`tdmpc2 evaluate`: SIGINT during the first of 3 episodes finishes it, reports it and exits 0."""
    import tdmpc2.envs
    from tdmpc2.cli import main

    trainer = trainer_for(tmp_path, "steps=70", "eval_episodes=0")
    trainer.train()
    make_env = tdmpc2.envs.make_env

    def signalling_env(*args, **kwargs):
        env, spec = make_env(*args, **kwargs)
        step, calls = env.step, [0]

        def stepping(action):
            calls[0] += 1
            if calls[0] == 3:
                os.kill(os.getpid(), signal.SIGINT)
            return step(action)

        env.step = stepping
        return env, spec

    monkeypatch.setattr(tdmpc2.envs, "make_env", signalling_env)
    previous = signal.getsignal(signal.SIGINT)  # default_int_handler, or SIG_IGN in a background job
    code = main(["evaluate", f"checkpoint={tmp_path / 'models' / 'final.pt'}", "eval_episodes=3", "progress=false"])
    out = capsys.readouterr().out
    assert code == 0 and "stopped (SIGINT) after 1 of 3 episodes" in out
    assert f"{SHORT}: reward" in out and "(1 episodes)" in out
    assert signal.getsignal(signal.SIGINT) is previous  # the command's handler is gone again


def test_a_signal_while_nothing_to_save_exits_at_once_with_code_0():
    """StopRequest.nothing_to_save: SIGTERM (and SIGINT) inside the block end the process at once, exit code 0,
    with the block's message, instead of waiting for the (long, uninterruptible) work in it to end."""
    script = (
        "import os, signal, threading\n"
        "from tdmpc2.stop import StopRequest\n"
        "stop = StopRequest()\n"
        "with stop.handle_signals(), stop.nothing_to_save('while compiling: nothing to save'):\n"
        "    os.kill(os.getpid(), signal.SIG{sig})\n"
        "    threading.Event().wait(600)\n"
        "print('not reached')\n"
    )
    for sig in ("TERM", "INT"):
        done = subprocess.run([sys.executable, "-c", script.format(sig=sig)], capture_output=True, text=True,
                              timeout=300)
        assert done.returncode == 0, done.stderr
        assert f"stopped (SIG{sig}) while compiling: nothing to save" in done.stderr
        assert "not reached" not in done.stdout


_CHILD = """
import pathlib, signal, sys, time
out = pathlib.Path(sys.argv[1])
got = []
for s in (signal.SIGINT, signal.SIGTERM):
    signal.signal(s, lambda signum, frame: got.append(signum))
out.mkdir()
(out / "started").write_text("")
while not got:
    time.sleep(0.01)
time.sleep(0.5)  # the safe stop and its checkpoint take a while; a second signal would arrive meanwhile
(out / "stopped").write_text(str(len(got)))
"""


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_benchmark_scripts_pass_a_stop_on_once_and_do_not_start_the_next_run(tmp_path, signum):
    """stop.run_in_turn (benchmarks/learning.py parity, multitask_own.py): a signal to the script reaches the
    training child exactly once (Ctrl-C in a terminal is not doubled into a stop-at-once), the script waits for
    the child's safe stop, exits with its code and starts no further run. subprocess.run would SIGKILL the child
    0.25 s after a Ctrl-C."""
    child = tmp_path / "child.py"
    child.write_text(_CHILD)
    script = (
        "import sys\n"
        "from tdmpc2.stop import run_in_turn\n"
        f"run_in_turn([sys.executable, {str(child)!r}, {str(tmp_path / 'first')!r}])\n"
        f"run_in_turn([sys.executable, {str(child)!r}, {str(tmp_path / 'second')!r}])\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    for _ in range(3000):
        if (tmp_path / "first" / "started").is_file():
            break
        threading.Event().wait(0.01)
    os.kill(parent.pid, signum)
    out, _ = parent.communicate(timeout=60)
    assert parent.returncode == 0
    assert (tmp_path / "first" / "stopped").read_text() == "1"  # one signal, and the stop completed
    assert not (tmp_path / "second").exists()
    assert f"stopped ({signal.Signals(signum).name}); rerun the same command to continue" in out


def test_runs_side_by_side_all_get_one_stop_and_nothing_new_starts(tmp_path):
    """stop.SideBySide (benchmarks/learning.py parity --jobs N): a signal to the script reaches every running child
    once; the script waits for their safe stops and starts nothing more."""
    child = tmp_path / "child.py"
    child.write_text(_CHILD)
    script = (
        "import sys\n"
        "from tdmpc2.stop import SideBySide\n"
        "with SideBySide(poll=0.05) as kids:\n"
        f"    kids.start('a', [sys.executable, {str(child)!r}, {str(tmp_path / 'a')!r}])\n"
        f"    kids.start('b', [sys.executable, {str(child)!r}, {str(tmp_path / 'b')!r}],\n"
        f"               log={str(tmp_path / 'b.log')!r})\n"
        "    ended = []\n"
        "    while kids.running:\n"
        "        ended += kids.wait()\n"
        "    if not kids.stopped:\n"
        f"        kids.start('c', [sys.executable, {str(child)!r}, {str(tmp_path / 'c')!r}])\n"
        "print(kids.stopped, sorted(ended))\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    for _ in range(3000):
        if (tmp_path / "a" / "started").is_file() and (tmp_path / "b" / "started").is_file():
            break
        threading.Event().wait(0.01)
    os.kill(parent.pid, signal.SIGTERM)
    out, _ = parent.communicate(timeout=60)
    assert parent.returncode == 0
    assert (tmp_path / "a" / "stopped").read_text() == (tmp_path / "b" / "stopped").read_text() == "1"
    assert not (tmp_path / "c").exists()
    assert out.strip() == "SIGTERM [('a', 0), ('b', 0)]"


def test_a_second_trainer_on_a_busy_run_folder_is_refused_until_the_first_returns(tmp_path, capsys):
    """Two processes appending to one run's logs, buffer and checkpoints would corrupt it: the second stops at
    once, naming the holder; once the first has returned, the same command resumes."""
    from tdmpc2.cli import main
    from tdmpc2.runs import RunInUseError

    work = tmp_path / "run"
    first = trainer_for(work, "save_buffer=true")
    with pytest.raises(RunInUseError, match=rf"{work} is in use: pid {os.getpid()} on .* is training in it"):
        trainer_for(work)
    args = ["train", *tiny_overrides(), *RUN, f"work_dir={work}", "resume=true"]
    assert main(args) == 2
    assert "is in use" in capsys.readouterr().err
    result = first.train()
    assert result.step == 200 and not result.interrupted
    again = trainer_for(work, "steps=240", "resume=true")  # free again: resumes from final state's checkpoint
    assert again.step == 200
    with pytest.raises(RunInUseError):  # a second train() takes the folder again: now held by the other trainer
        first.train()
    assert again.train().step == 240


def test_the_os_frees_a_killed_runs_folder(tmp_path):
    """flock is released by the OS when its process dies, even by SIGKILL: no stale lock to clean up."""
    from tdmpc2.runs import RunInUseError, RunLock

    code = ("import sys, time; from pathlib import Path; from tdmpc2.runs import RunLock; "
            "lock = RunLock(Path(sys.argv[1])); print('held', flush=True); time.sleep(600)")
    proc = subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        with pytest.raises(RunInUseError, match=f"pid {proc.pid} "):
            RunLock(tmp_path)
    finally:
        proc.kill()
        proc.wait()
    lock = RunLock(tmp_path)
    assert lock.held
    lock.release()
    lock.release()  # idempotent
    assert not lock.held


def test_a_csv_log_replaced_under_a_run_is_written_again_whole(tmp_path):
    """train.csv / eval.csv of a committed run folder replaced by an older version (git checkout/stash) while
    the run trains: the next row rewrites the whole file from the rows in memory instead of appending to the old
    content; removed, it is written again too."""
    from tdmpc2.logger import CSVLog

    path = tmp_path / "train.csv"
    log = CSVLog(path)
    for i in range(3):
        log.append({"agent_step": i, "x": i * 10})
    old = path.read_text()
    log.append({"agent_step": 3, "x": 30})
    path.unlink()
    path.write_text(old)  # a checkout brings back the 3-row version
    log.append({"agent_step": 4, "x": 40})
    with open(path, newline="") as f:
        assert [int(r["agent_step"]) for r in csv.DictReader(f)] == [0, 1, 2, 3, 4]
    path.unlink()
    log.append({"agent_step": 5, "x": 50})
    log.append({"agent_step": 6, "x": 60})  # appended normally again
    with open(path, newline="") as f:
        assert [int(r["agent_step"]) for r in csv.DictReader(f)] == [0, 1, 2, 3, 4, 5, 6]
    assert CSVLog(path).rows[-1] == {"agent_step": "6", "x": "60"}
