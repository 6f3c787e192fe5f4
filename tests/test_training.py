"""End-to-end on real DMControl cartpole: training updates weights, checkpoints round-trip, SIGKILL + resume,
evaluate command, clear errors for bad input and mismatched checkpoints."""

import csv
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import torch

from tdmpc2 import checkpoint as ckpt_io
from tdmpc2.agent import TDMPC2
from tdmpc2.cli import main
from tdmpc2.config import parse_overrides
from tdmpc2.convert import convert_official
from tdmpc2.trainer import OnlineTrainer

from .conftest import tiny_overrides

RUN = ["task=cartpole-balance", "steps=1000", "seed_steps=500", "eval_freq=500", "eval_episodes=1"]


def rows(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def cfg_std_bounds(x: float) -> bool:
    """Within the planner's [min_std, max_std] = [0.05, 2] (the paper's values)."""
    return 0.05 <= x <= 2.0


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    work = tmp_path_factory.mktemp("run")
    cfg = parse_overrides([*tiny_overrides(), *RUN, f"work_dir={work}"])
    trainer = OnlineTrainer(cfg)
    initial = {k: v.clone() for k, v in trainer.agent.model.state_dict().items()}
    result = trainer.train()
    return cfg, work, initial, result


@pytest.mark.slow
def test_training_runs_updates_and_changes_weights(trained):
    _, work, initial, result = trained
    assert result.step == 1000 and result.num_updates == 500 + 500
    final = result.agent.model.state_dict()
    changed = [k for k in initial if not torch.equal(initial[k], final[k])]
    assert {"encoder.0.weight", "dynamics.0.weight", "reward.2.weight", "Qs.layers.2.weight",
            "pi_net.2.weight"} <= set(changed)
    evals = rows(work / "eval.csv")
    assert [int(r["agent_step"]) for r in evals] == [0, 500, 1000]
    assert [int(r["step"]) for r in evals] == [0, 1000, 2000]  # environment frames (action repeat 2)
    for r in evals:  # one episode each: its spread is its return
        assert r["episode_reward_min"] == r["episode_reward"] == r["episode_reward_max"]
    train_rows = rows(work / "train.csv")
    assert len(train_rows) == 2 and float(train_rows[-1]["total_loss"]) > 0
    for key in ("consistency_loss", "reward_loss", "value_loss", "grad_norm", "pi_loss", "agent_steps_per_second"):
        assert key in train_rows[-1]
    # diagnostics: the planner's spread only once it plans (the first episode is random), the prior's spread
    assert train_rows[0]["plan_std"] == "" and cfg_std_bounds(float(train_rows[-1]["plan_std"]))
    assert 0 <= float(train_rows[-1]["plan_prior_share"]) <= 1
    assert -10 <= float(train_rows[-1]["pi_log_std"]) <= 2 and 0 <= float(train_rows[-1]["pi_saturation"]) <= 1
    assert (work / "config.json").is_file() and (work / "models" / "final.pt").is_file()


@pytest.mark.slow
def test_checkpoint_is_complete_and_gives_identical_actions(trained):
    cfg, work, _, result = trained
    ckpt = ckpt_io.load_file(work / "models" / "final.pt")
    assert ckpt["version"] == ckpt_io.VERSION
    assert {"model", "optim", "pi_optim", "scale"} <= set(ckpt["agent"])
    assert ckpt["trainer"]["step"] == 1000 and ckpt["trainer"]["num_updates"] == 1000
    other = TDMPC2(cfg, result.agent.spec)
    other.load_state_dict(ckpt["agent"])
    obs = torch.randn(2, 5)
    torch.manual_seed(3)
    a = result.agent.act(obs, t0=True, eval_mode=True)
    torch.manual_seed(3)
    b = other.act(obs, t0=True, eval_mode=True)
    assert torch.equal(a, b)
    assert torch.equal(other.scale.value, result.agent.scale.value)


@pytest.mark.slow
def test_evaluate_command(trained, capsys):
    _, work, _, _ = trained
    assert main(["evaluate", f"checkpoint={work / 'models' / 'final.pt'}", "eval_episodes=1"]) == 0
    assert "cartpole-balance: reward" in capsys.readouterr().out


@pytest.mark.slow
def test_evaluate_takes_the_fast_path_of_this_machine_not_the_recorded_one(trained, tmp_path, monkeypatch, capsys):
    """A run records its fast path resolved for its machine (dtype=bfloat16 where the CPU has bf16 instructions);
    evaluating its checkpoint elsewhere resolves device, compile, dtype and fused kernels again (auto), unless the
    command line gives them, while the learning settings still come from the record."""
    from tdmpc2 import agent as agent_mod

    _, work, _, _ = trained
    ckpt = torch.load(work / "models" / "final.pt", map_location="cpu", weights_only=False)
    ckpt["config"].update(dtype="bfloat16", compile=True, fused_kernels=True)
    moved = tmp_path / "from-another-machine.pt"
    torch.save(ckpt, moved)
    seen = []
    real_init = agent_mod.TDMPC2.__init__

    def init(self, cfg, spec, device=None):
        seen.append(cfg)
        real_init(self, cfg, spec, device)

    monkeypatch.setattr(agent_mod.TDMPC2, "__init__", init)
    assert main(["evaluate", f"checkpoint={moved}", "eval_episodes=1", "compile=false"]) == 0
    assert main(["evaluate", f"checkpoint={moved}", "eval_episodes=1", "compile=false", "dtype=float32"]) == 0
    capsys.readouterr()
    first, second = seen
    assert (first.dtype, first.fused_kernels, first.device, first.compile) == ("auto", None, "auto", False)
    assert second.dtype == "float32"
    assert (first.task, first.mlp_dim, first.entropy) == (ckpt["config"]["task"], ckpt["config"]["mlp_dim"],
                                                         ckpt["config"]["entropy"])


@pytest.mark.slow
def test_evaluation_reports_the_spread_of_its_episodes(trained):
    """An evaluation's min and max are those of its episodes' returns (eval.csv's episode_reward_min/_max tell
    one fallen episode from a fallen policy)."""
    from tdmpc2.envs import make_env
    from tdmpc2.evaluation import evaluate

    cfg, _, _, result = trained
    env, _ = make_env(cfg)
    returns: list[float] = []
    out = evaluate(result.agent, env, 3, seed=5, on_episode=lambda i, r: returns.append(r["episode_reward"]))
    env.close()
    assert out["episodes"] == 3 and len(returns) == 3
    assert out["episode_reward_min"] == min(returns) and out["episode_reward_max"] == max(returns)
    assert out["episode_reward"] == pytest.approx(sum(returns) / 3)


@pytest.mark.slow
def test_mismatched_checkpoint_says_what_differs(trained, capsys):
    _, work, _, _ = trained
    code = main(["evaluate", f"checkpoint={work / 'models' / 'final.pt'}", "task=cartpole-balance",
                 "model_size=5", "eval_episodes=1"])
    err = capsys.readouterr().err
    assert code == 2 and "does not match" in err and "mlp_dim" in err


@pytest.mark.slow
def test_resume_after_sigkill(tmp_path):
    """Kill the training process with SIGKILL after its first checkpoint; rerun with resume=true."""
    args = [*tiny_overrides(), *RUN, "checkpoint_freq=500", "save_buffer=true", f"work_dir={tmp_path / 'run'}"]
    cmd = [sys.executable, "-m", "tdmpc2", "train", *args]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    ckpt = tmp_path / "run" / "models" / "checkpoint.pt"
    with open(tmp_path / "stderr.txt", "w") as err:
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=err)
    # Wait for the event, not for a time: the first checkpoint (written atomically, at agent step 500) appears,
    # or the process ends. The timer only keeps a hung run from hanging the test suite.
    guard = threading.Timer(1800, proc.kill)
    guard.start()
    try:
        while not ckpt.exists() and proc.poll() is None:
            threading.Event().wait(0.05)
    finally:
        guard.cancel()
    assert ckpt.exists(), (tmp_path / "stderr.txt").read_text()[-2000:]
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    saved = ckpt_io.load_file(ckpt)
    assert saved["trainer"]["step"] == 500 and saved["buffer"] is not None
    # timeout: a hang guard only, far above the run's duration on any machine
    out = subprocess.run([*cmd, "resume=true"], env=env, capture_output=True, text=True, timeout=1800)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "resumed from" in out.stdout
    run = tmp_path / "run"
    evals = [int(r["agent_step"]) for r in rows(run / "eval.csv")]
    assert evals == [0, 500, 1000]  # nothing lost, nothing duplicated
    final = ckpt_io.load_file(run / "models" / "final.pt")
    assert final["trainer"]["step"] == 1000 and final["trainer"]["num_updates"] == 1000
    assert not list((run / "models").glob(".*.tmp"))  # no temp files left behind


def test_official_checkpoint_conversion_round_trip():
    cfg = parse_overrides(tiny_overrides())
    agent = TDMPC2(cfg, OnlineTrainer.__init__.__globals__["EnvSpec"](
        task="cartpole-balance", domain="dmcontrol", obs_shape=(5,), action_dim=1, episode_length=500))
    ours = agent.model.state_dict()
    names = ("weight", "bias", "ln.weight", "ln.bias")
    official = {"log_std_min": torch.tensor(-10), "log_std_dif": torch.tensor(12)}
    for k, v in ours.items():
        for mine, theirs in (("encoder.", "_encoder.state."), ("dynamics.", "_dynamics."), ("reward.", "_reward."),
                             ("pi_net.", "_pi.")):
            if k.startswith(mine):
                official[theirs + k[len(mine):]] = v
    for layer in range(3):  # old flat format: index = 4 * layer + name
        for j, name in enumerate(names):
            key = f"Qs.layers.{layer}.{name}"
            if key in ours:
                official[f"_Qs.params.{4 * layer + j}"] = ours[key]
                official[f"_target_Qs.params.{4 * layer + j}"] = ours["target_" + key]
    converted = convert_official({"model": official})
    assert set(converted) == set(ours)
    assert all(torch.equal(converted[k], ours[k]) for k in ours)


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["train", "task=cartpole-balanse"], "Did you mean: cartpole-balance"),
        (["train", "task=cartpole-balance", "horizn=5"], "Did you mean: horizon"),
        (["evaluate", "checkpoint=/nonexistent.pt"], "does not exist"),
        (["train", "task=mt80"], "give data_dir=PATH"),
    ],
)
def test_cli_errors_are_clear(argv, needle, capsys):
    code = main(argv)
    captured = capsys.readouterr()
    assert code == 2 and needle in captured.err


def test_describe_from_task_set_facts(capsys):
    assert main(["describe", "task=mt80", "model_size=5"]) == 0
    out = capsys.readouterr().out
    assert "5,389,930" in out and "167,936" in out and "3,156,985" in out


@pytest.mark.slow
def test_pixel_observations_train(tmp_path):
    """obs=rgb: 64x64 renders with 3 stacked frames through the conv encoder; updates run and change weights."""
    # render=fast: the same observation path at a fraction of the rendering cost (test_render.py covers both);
    # a short seed phase: updates start when the first episode ends (step 500), 20 pretraining updates then.
    args = [*tiny_overrides(num_channels=8, latent_dim=128), "obs=rgb", "render=fast", "task=cartpole-swingup",
            "steps=503", "seed_steps=20", "eval_freq=100000", "eval_episodes=0", "final_eval_episodes=0",
            f"work_dir={tmp_path}"]
    trainer = OnlineTrainer(parse_overrides(args))
    assert trainer.spec.obs_shape == (9, 64, 64)
    before = {k: v.clone() for k, v in trainer.agent.model.state_dict().items()}
    result = trainer.train()
    assert result.num_updates > 0
    after = result.agent.model.state_dict()
    for conv in ("encoder.2.weight", "encoder.8.weight"):  # first and last conv layers
        assert not torch.equal(before[conv], after[conv]), conv
    batch = trainer.buffer.sample()
    assert batch.obs.dtype == torch.uint8 and batch.obs.shape[2:] == (9, 64, 64)
    # the renders' stacks are stored by their newest frame, and come back whole
    assert trainer.buffer.frames == 3 and trainer.buffer._data["obs"].shape[1:] == (3, 64, 64)
    ep = trainer.buffer.episodes()[0]["obs"]
    assert torch.equal(ep[5, :3], ep[3, 6:]) and torch.equal(ep[0, :3], ep[0, 6:])  # slot 0 of t = newest of t-2


def test_metric_sums_mean_and_hold_no_update_outputs():
    """The trainers' metric accumulator gives the per-key mean of the updates' metrics (any dtype) and keeps one
    running tensor per key, not the updates' own outputs (retaining those grew compiled runs by ~2 MB/update)."""
    from tdmpc2.runs import MetricSums

    sums = MetricSums()
    outputs = [{"loss": torch.tensor(v), "norm": torch.tensor(2 * v, dtype=torch.bfloat16)} for v in (1.0, 2.0, 6.0)]
    for m in outputs:
        sums.append(m)
    assert len(sums) == 3
    assert sums.means() == {"loss": 3.0, "norm": 6.0}
    held = {id(t) for t in sums.sums.values()}
    assert not held & {id(t) for m in outputs for t in m.values()}
    sums.clear()
    assert sums.means() == {} and len(sums) == 0
