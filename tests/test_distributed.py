"""Data-parallel training (tdmpc2.distributed) with 2 gloo processes on the CPU.

* The update: 2 ranks with half of a batch each end at the same weights, optimizer state and running Q scale as
  one process with the whole batch (up to float32 summation order), and both ranks hold bit-identical weights.
* The online command under torchrun: SIGTERM to the job stops both ranks at the same safe point with consistent
  per-rank checkpoints; the same command with resume=true finishes with the right counts.
* A rank that dies (SIGKILL) or hangs (SIGSTOP, caught by dist_timeout) ends the job with a non-zero exit and a
  message saying so, instead of a hang.
"""

from __future__ import annotations

import contextlib
import csv
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp

from tdmpc2 import checkpoint as ckpt_io
from tdmpc2 import distributed
from tdmpc2.agent import TDMPC2, Batch
from tdmpc2.config import parse_overrides
from tdmpc2.envs.spec import EnvSpec

from .conftest import tiny_overrides

ROOT = Path(__file__).resolve().parents[1]
TORCHRUN = Path(sys.executable).with_name("torchrun")
HALF = 8  # slices per rank; the single process gets 2 * HALF
UPDATES = 4
SPEC = EnvSpec(task="cartpole-balance", domain="dmcontrol", obs_shape=(5,), action_dim=1, episode_length=1000)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def short_factory(seed: int = 0):
    """cartpole-balance behind a 40-step time limit (``task=tests.test_distributed:short_factory``): episodes end
    often, so a few hundred agent steps have updates, evaluations and checkpoints."""
    from gymnasium.wrappers import TimeLimit

    from tdmpc2.envs.dmcontrol import DMControlEnv

    return TimeLimit(DMControlEnv("cartpole-balance", seed), max_episode_steps=40)


# -- stop agreement and set-up (fast, no processes) ---------------------------------------------------------------
def test_a_deferred_stop_waits_for_the_agreement_of_the_ranks():
    from tdmpc2.stop import StopRequest

    others = [False]  # what the other ranks have pending
    stop = StopRequest()
    stop.defer(lambda mine: mine or others[0], announce=False)
    stop.request("SIGTERM")
    assert not stop and stop.local()  # pending: the loops go on until their next safe point; rank 0's eval stops
    assert stop.agree() and stop.reason == "SIGTERM"
    quiet = StopRequest()
    quiet.defer(lambda mine: mine or others[0], announce=False)
    assert not quiet.agree() and not quiet.local()
    others[0] = True
    assert quiet.agree() and quiet.reason == "stop on another rank"


def test_a_repeated_signal_within_the_window_is_the_same_stop():
    """Ctrl-C under torchrun arrives twice (terminal, then forwarded): one stop; a later signal stops at once."""
    from tdmpc2.stop import StopRequest

    stop = StopRequest()
    stop.defer(lambda mine: mine, announce=False)
    stop._handler(signal.SIGINT, None)
    stop._handler(signal.SIGINT, None)
    assert stop.count == 1 and not stop.forced and stop.pending == "SIGINT"
    stop._first_signal -= 10
    with pytest.raises(KeyboardInterrupt):
        stop._handler(signal.SIGINT, None)
    assert stop.forced


def test_init_without_a_launcher_is_a_single_process(monkeypatch):
    from tdmpc2.config import ConfigError

    cfg = parse_overrides(tiny_overrides(task="cartpole-balance"))
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    assert distributed.init(cfg) == (cfg, None) and distributed.current() is None
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.delenv("MASTER_ADDR", raising=False)
    with pytest.raises(ConfigError, match="torchrun --nproc_per_node"):
        distributed.init(cfg)
    assert distributed.rank_seed(1, 0) == 1 and distributed.rank_seed(1, 2) == 1 + 2 * distributed.RANK_SEED_STRIDE


# -- the update: 2 x half batch == 1 x whole batch ---------------------------------------------------------------
def _update_cfg(batch_size: int):
    # dropout=0: its masks would be drawn per row, so a half batch cannot draw the whole batch's. tau=1: the scale
    # is this batch's percentile range itself (with the default 0.01 it would hardly move from 1 in 4 updates).
    return parse_overrides(tiny_overrides(task="cartpole-balance", batch_size=batch_size, dropout=0, tau=1.0))


def _batches() -> list[Batch]:
    """UPDATES batches of 2 * HALF slices (H = 3), fixed by a seed."""
    g = torch.Generator().manual_seed(7)
    H, B = 3, 2 * HALF
    return [Batch(torch.randn(H + 1, B, 5, generator=g), torch.rand(H, B, 1, generator=g) * 2 - 1,
                  torch.randn(H, B, 1, generator=g), torch.zeros(H, B, 1)) for _ in range(UPDATES)]


def _columns(batch: Batch, lo: int, hi: int) -> Batch:
    return Batch(batch.obs[:, lo:hi], batch.action[:, lo:hi], batch.reward[:, lo:hi], batch.terminated[:, lo:hi])


def _fixed_noise(offset: int):
    """A replacement for torch.randn_like that gives the policy's (T, B, A) sampling noise as columns
    offset..offset+B of a fixed (T, 2 * HALF, A) table (one table per call of the update, in call order): a rank
    with half the batch gets exactly the noise of its half of the whole batch."""
    real, calls = torch.randn_like, [0]

    def randn_like(x: torch.Tensor, *args, **kwargs) -> torch.Tensor:
        if x.dim() != 3:
            return real(x, *args, **kwargs)
        calls[0] += 1
        T, B, A = x.shape
        table = torch.randn(T, 2 * HALF, A, generator=torch.Generator().manual_seed(100 + calls[0]))
        return table[:, offset:offset + B].to(x.dtype)

    return randn_like


def _agent(batch_size: int) -> TDMPC2:
    """The same initial agent everywhere; random Q weights (the paper's zero-initialised last layer gives Q = 0 and
    a scale stuck at 1) so that the running scale is exercised."""
    torch.manual_seed(0)
    agent = TDMPC2(_update_cfg(batch_size), SPEC)
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for p in agent.model.Qs.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.3)
        agent.model.target_Qs.load_state_dict(agent.model.Qs.state_dict())
    return agent


def _train(agent: TDMPC2, lo: int, hi: int) -> dict:
    """UPDATES updates on columns lo..hi of the batches; the update's other draws (the random pair of Qs) come from
    a torch seed that is the same for every process and update."""
    scales = []
    for k, batch in enumerate(_batches()):
        torch.manual_seed(1000 + k)
        agent.update(_columns(batch, lo, hi))
        scales.append(agent.scale.value.clone())
    return {"agent": agent.state_dict(), "scales": torch.cat(scales)}


def _rank_worker(rank: int, port: int, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE="2", RANK=str(rank),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    cfg, dist = distributed.init(_update_cfg(HALF))
    assert dist is not None and dist.world_size == 2 and cfg.device == "cpu"
    torch.randn_like = _fixed_noise(rank * HALF)
    agent = _agent(HALF)
    agent.enable_distributed(dist)
    torch.save(_train(agent, rank * HALF, (rank + 1) * HALF), Path(out) / f"rank{rank}.pt")
    dist.close()


def _close(a: torch.Tensor, b: torch.Tensor, what: str, tol: float = 5e-6) -> None:
    """||a - b|| <= tol * ||b||. Not bitwise: in float32 the all_reduce sums the ranks' (pre-divided) gradients in
    another order than one process's batch mean, and the forward passes run at another batch size (other matmul
    blocking). Measured after 4 updates: weights 5e-7, Adam moments 1.4e-6, scale 7e-7 (element-wise relative
    errors are larger only for elements near zero, hence the norm)."""
    err = float((a.double() - b.double()).norm())
    assert err <= tol * float(b.double().norm()) + 1e-12, f"{what}: relative error {err / float(b.norm()):.2e}"


def _max_rel(a: dict, b: dict) -> float:
    return max(float((a[k] - b[k]).abs().max() / (b[k].abs().max() + 1e-12)) for k in a if a[k].is_floating_point())


@pytest.mark.slow
def test_two_ranks_with_half_batches_equal_one_process_with_the_whole_batch(tmp_path, monkeypatch):
    """Weights, Adam moments and step counts, and the running scale after 4 updates of 2 gloo ranks (8 slices
    each, gradients averaged, scale from the gathered Q values) equal those of one process with the 16 slices.
    Covers: the world-model and policy gradient averaging, clipping on the averaged gradients, the gathered
    percentile scale, the broadcast of rank 0's weights. Randomness: dropout 0; the policy noise is fed per slice
    (the same for a slice wherever it is computed); the random Q pair comes from the same torch seed."""
    mp.spawn(_rank_worker, args=(free_port(), str(tmp_path)), nprocs=2, join=True)
    r0, r1 = (torch.load(tmp_path / f"rank{r}.pt", weights_only=False) for r in (0, 1))
    monkeypatch.setattr(torch, "randn_like", _fixed_noise(0))
    whole = _train(_agent(2 * HALF), 0, 2 * HALF)
    monkeypatch.setattr(torch, "randn_like", _fixed_noise(0))
    half = _train(_agent(HALF), 0, HALF)  # what rank 0 would reach alone

    m0, m1, mw, mh = (x["agent"]["model"] for x in (r0, r1, whole, half))
    for k in m0:
        assert torch.equal(m0[k], m1[k]), f"ranks differ in {k}"  # the same averaged gradients, the same steps
        _close(m0[k], mw[k], k)
    assert _max_rel(mh, mw) > 100 * _max_rel(m0, mw)  # the half batch alone is far off: the averaging matters
    initial = _agent(2 * HALF).model.state_dict()
    assert not torch.equal(initial["encoder.0.weight"], mw["encoder.0.weight"])
    assert not torch.equal(initial["pi_net.0.weight"], mw["pi_net.0.weight"])
    for opt in ("optim", "pi_optim"):
        s0, sw = r0["agent"][opt]["state"], whole["agent"][opt]["state"]
        assert s0.keys() == sw.keys()
        for i in s0:
            assert int(s0[i]["step"]) == int(sw[i]["step"]) == UPDATES
            _close(s0[i]["exp_avg"], sw[i]["exp_avg"], f"{opt} exp_avg {i}", tol=1e-5)
            _close(s0[i]["exp_avg_sq"], sw[i]["exp_avg_sq"], f"{opt} exp_avg_sq {i}", tol=1e-5)
    _close(r0["scales"], whole["scales"], "scale")
    assert torch.equal(r0["scales"], r1["scales"])
    assert (whole["scales"] > 1).all()  # the percentile range decides it (not the clamp at 1)
    assert not torch.allclose(half["scales"], whole["scales"], rtol=1e-3)  # a half batch's scale differs


# -- the command under torchrun ----------------------------------------------------------------------------------
RUN = ["task=tests.test_distributed:short_factory", "steps=300", "seed_steps=60", "eval_freq=100", "eval_episodes=1",
       "checkpoint_freq=80"]


def _torchrun(work: Path, *extra: str) -> list[str]:
    return [str(TORCHRUN), "--nproc_per_node=2", f"--master_port={free_port()}", "-m", "tdmpc2", "train",
            *tiny_overrides(), *RUN, f"work_dir={work}", *extra]


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl", "PYTHONPATH": str(ROOT)}


def _rows(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    with open(path) as f:
        return list(csv.DictReader(f))


def _wait_for_rows(proc: subprocess.Popen, log: Path, n: int, limit: float = 900) -> None:
    """Until rank 0 has logged ``n`` episodes (an event, not a time; ``limit`` only keeps a hung run from hanging
    the suite)."""
    end = time.monotonic() + limit
    while proc.poll() is None and len(_rows(log)) < n and time.monotonic() < end:
        time.sleep(0.2)
    assert proc.poll() is None, "the run ended before the event"


def _workers(pid: int) -> dict[int, int]:
    """rank -> pid of torchrun's worker processes (from their environment; Linux /proc)."""
    out = {}
    kids = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout.split()
    for kid in kids:
        env = Path(f"/proc/{kid}/environ").read_bytes().split(b"\0")
        ranks = [e.split(b"=", 1)[1] for e in env if e.startswith(b"RANK=")]
        if ranks:
            out[int(ranks[0])] = int(kid)
    return out


def _consistent(trainer: dict, buffer: dict) -> None:
    """Every agent step of this rank is in its buffer (or counted as unstored), and the updates are whole."""
    assert int(sum(buffer["lens"] - 1)) == trainer["step"] - trainer["unstored_steps"]


@pytest.mark.slow
def test_sigterm_to_the_job_stops_every_rank_at_one_safe_point_and_resumes(tmp_path):
    proc = subprocess.Popen(_torchrun(tmp_path), env=_env(), cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        _wait_for_rows(proc, tmp_path / "train.csv", 3)  # updates run from agent step 60
        proc.send_signal(signal.SIGTERM)  # to torchrun, which forwards it to both ranks
        out, _ = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert "stopped (SIGTERM) at agent step" in out and "rerun the same command with resume=true" in out, out
    assert "rank 1" not in out, out  # rank 0 speaks for the job
    assert "done:" not in out and "the same command continues it" in out, out  # the last line says it stopped
    main = ckpt_io.load_file(tmp_path / "models" / "checkpoint.pt")
    rank1 = ckpt_io.load_file(tmp_path / "rank1" / "models" / "checkpoint.pt")
    t0, t1 = main["trainer"], rank1["trainer"]
    assert 60 < t0["step"] < 300, "the stop came after the run or before the updates"
    # The same safe point on both ranks: step, updates and owed updates agree; each buffer holds its own steps.
    for key in ("step", "num_updates", "pending_updates", "evals"):
        assert t0[key] == t1[key], key
    assert t0["num_updates"] > 0 and "agent" not in rank1
    _consistent(t0, main["buffer"])
    _consistent(t1, rank1["buffer"])
    assert (tmp_path / "rank1" / "buffer" / "store.json").is_file()
    optim = {int(v["step"]) for v in main["agent"]["optim"]["state"].values()}
    assert optim == {t0["num_updates"]}
    stopped_weights = main["agent"]["model"]

    done = subprocess.run(_torchrun(tmp_path, "resume=true"), env=_env(), cwd=ROOT, capture_output=True, text=True,
                          timeout=900)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert f"resumed from {tmp_path / 'models' / 'checkpoint.pt'} at agent step {t0['step']:,}" in done.stdout
    final = ckpt_io.load_file(tmp_path / "models" / "final.pt")
    assert final["trainer"]["step"] == 300 and final["trainer"]["num_updates"] == 300
    assert ckpt_io.load_file(tmp_path / "rank1" / "models" / "checkpoint.pt")["trainer"]["num_updates"] == 300
    assert [int(r["agent_step"]) for r in _rows(tmp_path / "eval.csv")] == [0, 100, 200, 300]
    changed = [k for k, v in final["agent"]["model"].items() if not torch.equal(v, stopped_weights[k])]
    assert any(k.startswith("encoder") for k in changed) and any(k.startswith("pi_net") for k in changed)
    assert not (tmp_path / "rank1" / "eval.csv").exists() and not (tmp_path / "rank1" / "config.json").exists()
    # Rank 1 logs its own episodes and losses (its own batches) beside its state, across the stop and resume.
    r0, r1 = _rows(tmp_path / "train.csv"), _rows(tmp_path / "rank1" / "train.csv")
    assert [r["agent_step"] for r in r1] == [r["agent_step"] for r in r0]  # lockstep, 40-step episodes
    assert int(r1[-1]["agent_step"]) > t0["step"]  # rows of the resumed part too
    losses = [(a["consistency_loss"], b["consistency_loss"]) for a, b in zip(r0, r1, strict=True)
              if a.get("consistency_loss")]
    assert losses and any(a != b for a, b in losses)


@pytest.mark.slow
@pytest.mark.parametrize("how", ["killed", "hung"])
def test_a_rank_that_dies_or_hangs_ends_the_job_with_an_error(tmp_path, how):
    """SIGKILL: torchrun notices the dead worker, stops the other and exits non-zero naming rank 1. SIGSTOP (a
    rank that hangs): rank 0's next collective times out after dist_timeout=10 s with our message."""
    cmd = _torchrun(tmp_path, "steps=100000", "dist_timeout=10")
    proc = subprocess.Popen(cmd, env=_env(), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    rank1 = None
    try:
        _wait_for_rows(proc, tmp_path / "train.csv", 2)
        rank1 = _workers(proc.pid)[1]
        os.kill(rank1, signal.SIGKILL if how == "killed" else signal.SIGSTOP)
        t = time.monotonic()
        out, _ = proc.communicate(timeout=150)
        took = time.monotonic() - t
    finally:
        proc.kill()
        if rank1 is not None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(rank1, signal.SIGKILL)
    assert proc.returncode != 0, out[-3000:]
    # hung: dist_timeout (10 s), then torchrun waits 30 s for the stopped worker to end before its SIGKILL
    assert took < 120
    if how == "killed":
        assert "ChildFailedError" in out and "rank      : 1" in out, out[-3000:]
    else:
        assert "error: rank 0 of 2:" in out and "dist_timeout=10 s" in out, out[-3000:]


@pytest.mark.slow
def test_offline_training_on_two_ranks_evaluates_on_rank_0_and_saves_once(tmp_path):
    """2 ranks on one dataset: rank 0 evaluates at iterations 0, 10 and 20 (rank 1 waits) and writes the logs and
    checkpoints; the updates changed the weights between the checkpoints."""
    from .test_multitask import _write_dataset

    data = tmp_path / "data"
    data.mkdir()
    _write_dataset(data / "chunk_0.pt", tensordict=False)
    work = tmp_path / "run"
    cmd = [str(TORCHRUN), "--nproc_per_node=2", f"--master_port={free_port()}", "-m", "tdmpc2", "train",
           *tiny_overrides(task="mt30", data_dir=data, work_dir=work, steps=20, eval_freq=10, eval_episodes=1,
                           eval_tasks="cartpole-balance")]
    done = subprocess.run(cmd, env=_env(), cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "global batch 16" in done.stdout and done.stdout.count("done: 20 updates") == 1
    assert [int(r["iteration"]) for r in _rows(work / "eval.csv")] == [0, 10, 20]
    assert [int(r["iteration"]) for r in _rows(work / "train.csv")] == [10, 20]
    final, mid = (ckpt_io.load_file(work / "models" / name) for name in ("final.pt", "10.pt"))
    assert final["trainer"]["num_updates"] == 20 and not (work / "rank1").exists()
    changed = [k for k, v in final["agent"]["model"].items() if not torch.equal(v, mid["agent"]["model"][k])]
    assert any(k.startswith("task_emb") for k in changed) and any(k.startswith("pi_net") for k in changed)
