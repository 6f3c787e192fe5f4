"""Speed benchmark: milliseconds per planning call and per update, achieved GFLOP/s against a measured matmul
peak, and agent steps/s of the training loop (``tdmpc2 bench task=cartpole-swingup model_size=1``).

Timings are medians over repeats (machines here are shared and noisy); compare configurations as ratios measured
in the same process.
"""

from __future__ import annotations

import json
import platform
import resource
import statistics
import time
from pathlib import Path
from typing import Any

import torch

from .agent import TDMPC2
from .config import Config, ConfigError, parse_overrides
from .envs import make_env
from .usage import BENCH_KEYS  # the extra keys' defaults, as `tdmpc2 bench --help` shows them


def _int_default(key: str) -> int:
    """The default of an integer ``tdmpc2 bench`` key."""
    value = BENCH_KEYS[key].default
    if not isinstance(value, int):
        raise TypeError(f"bench key {key}: default {value!r} is not an integer")
    return value


def _median_ms(fn, repeats: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


def _flops(fn) -> int:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


def matmul_peak_gflops(dtype: torch.dtype, n: int = 512, repeats: int = 20) -> float:
    """Measured throughput of a square n x n matmul (the bound of MLP-shaped work) in GFLOP/s."""
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    ms = _median_ms(lambda: a @ b, repeats, warmup=3)
    return 2 * n**3 / (ms * 1e-3) / 1e9


def profile_ops(fn, calls: int = 3, top: int = 10) -> list[dict]:
    """The ``top`` ops with the most own (self) CPU time over ``calls`` calls of ``fn``, from torch.profiler:
    ``[{"op", "ms_per_call", "share", "calls_per_call"}]``, ``share`` of the profiled own time of all ops."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(calls):
            fn()
    events = [e for e in prof.key_averages() if e.self_cpu_time_total > 0]
    total = sum(e.self_cpu_time_total for e in events) or 1.0
    events.sort(key=lambda e: e.self_cpu_time_total, reverse=True)
    return [{"op": e.key, "ms_per_call": e.self_cpu_time_total / 1e3 / calls,
             "share": e.self_cpu_time_total / total, "calls_per_call": e.count / calls} for e in events[:top]]


def bench_agent(args: list[str], repeats: int = 10, loop_steps: int = 0, profile: int = 0) -> dict:
    """Time plan() and update() of an agent configured by ``args`` (key=value) on synthetic inputs of the
    task's shapes; optionally run ``loop_steps`` agent steps of the real training loop after seeding, and with
    ``profile`` > 0 report the ``profile`` ops with the most own time in planning and in updates.

    With ``num_envs=N`` a planning call plans for N observations at once; the estimate of agent steps/s is then
    N / (plan + N * update), since every agent step of every env is followed by one update."""
    if profile:
        # Compiled code shows as whole graphs unless inductor wraps each of its kernels in a profiler record: a
        # code-generation setting, so it holds while the agent compiles (it adds a little to every kernel call),
        # and only then (the process may compile other things afterwards).
        import torch._inductor.config as inductor_config

        with inductor_config.patch({"cpp.enable_kernel_profile": True}):
            return _bench_agent(args, repeats, loop_steps, profile)
    return _bench_agent(args, repeats, loop_steps, profile)


def _bench_agent(args: list[str], repeats: int, loop_steps: int, profile: int) -> dict:
    cfg = parse_overrides(args)
    env, spec = make_env(cfg)
    agent = TDMPC2(cfg, spec)
    B, H = cfg.batch_size, cfg.horizon
    obs = torch.as_tensor(env.reset(seed=0)[0]).unsqueeze(0)
    obs = obs if obs.dtype == torch.uint8 else obs.float()
    from .agent import Batch

    batch = Batch(
        obs=obs.expand(H + 1, B, *obs.shape[1:]).clone() + (0 if obs.dtype == torch.uint8 else
                                                            0.01 * torch.randn(H + 1, B, *obs.shape[1:])),
        action=torch.rand(H, B, spec.action_dim) * 2 - 1,
        reward=torch.rand(H, B, 1),
        terminated=torch.zeros(H, B, 1),
        # task sets (mt30/mt80): a batch spread over the set's tasks, as sampled from its dataset
        task=torch.arange(B) % len(spec.tasks) if spec.multitask else None,
    )
    # num_envs=N: one batched planning call for N observations per vector step, and N updates (UTD per agent step).
    n = cfg.num_envs
    obs_n = obs.expand(n, *obs.shape[1:]).clone()
    task_n = torch.arange(n) % len(spec.tasks) if spec.multitask else None
    act = lambda: agent.act(obs_n, t0=False, task=task_n)
    upd = lambda: agent.update(batch)["total_loss"].item()
    plan_ms = _median_ms(act, repeats)
    update_ms = _median_ms(upd, repeats)
    # Profiled before the FLOP count: under FlopCounterMode the compiled functions run again in another variant.
    ops = {"plan": profile_ops(act, top=profile), "update": profile_ops(upd, top=profile)} if profile else None
    plan_flops, update_flops = _flops(act), _flops(upd)
    result: dict[str, Any] = {
        "args": " ".join(args),
        "compile": agent.cfg.compile,  # as resolved (compile/dtype "auto" depend on the device)
        "dtype": agent.cfg.dtype,
        "fused_kernels": agent.cfg.fused_kernels,
        "plan_ms": plan_ms,
        "update_ms": update_ms,
        "plan_gflop": plan_flops / 1e9,
        "update_gflop": update_flops / 1e9,
        "plan_gflops_per_s": plan_flops / (plan_ms * 1e6),
        "update_gflops_per_s": update_flops / (update_ms * 1e6),
        "num_envs": n,
        "est_agent_steps_per_s": n * 1e3 / (plan_ms + n * update_ms),
    }
    if ops is not None:
        result["profile"] = ops
    if loop_steps and spec.multitask and cfg.multitask:
        result["loop_note"] = "task sets train offline: no online loop to time"
        loop_steps = 0
    if loop_steps:
        # The loop's trainer builds its own agent. With the compiled graphs of this one still cached, its loop ran
        # at half the speed of the same loop in a fresh process (4.7 vs 9.4 agent steps/s, model_size=1), so they
        # are dropped first.
        del agent, act, upd
        torch._dynamo.reset()
        result.update(_loop_rate(cfg, spec.episode_length, loop_steps))
    result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if torch.cuda.is_available():
        result["peak_cuda_mb"] = torch.cuda.max_memory_allocated() / 2**20
    env.close()
    return result


def _loop_rate(cfg: Config, episode_length: int, loop_steps: int) -> dict:
    """Agent steps/s of the real training loop (env steps, planning, buffer, one update per agent step), without
    evaluation: the median over the episodes that started after seeding, skipping the one that contains the burst of
    seed-phase updates. One episode of random actions seeds the buffer."""
    import csv
    import tempfile

    from .trainer import OnlineTrainer

    seed = episode_length * cfg.num_envs
    with tempfile.TemporaryDirectory() as work:
        loop_cfg = cfg.replace(steps=seed + loop_steps, seed_steps=seed, eval_episodes=0, save_agent=False,
                               save_csv=True, progress=False, tensorboard=False, work_dir=work)
        OnlineTrainer(loop_cfg).train()
        csv_path = next(Path(work).rglob("train.csv"))
        with open(csv_path) as f:
            rows = [r for r in csv.DictReader(f) if int(r["num_updates"]) > 0]
    clean = [float(r["agent_steps_per_second"]) for r in rows[cfg.num_envs:]]
    if not clean:
        return {"loop_agent_steps_per_s": None,
                "loop_note": f"loop_steps={loop_steps} is too short: give at least {2 * seed} (two episodes)"}
    return {"loop_agent_steps_per_s": statistics.median(clean), "loop_episodes": len(clean)}


def machine() -> dict:
    return {
        "platform": platform.platform(),
        "processor": platform.processor(),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "cuda": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
        "date": time.strftime("%Y-%m-%d %H:%M"),
    }


def main(args: list[str]) -> int:
    """``tdmpc2 bench [repeats=N] [loop_steps=N] [profile=N] key=value ...``: prints the results as JSON."""
    own = {key: _int_default(key) for key in BENCH_KEYS}
    rest: list[str] = []
    for a in args:
        key, _, value = a.partition("=")
        if key in own:
            if not value.isdigit() or (key == "repeats" and int(value) < 1):
                raise ConfigError(f"{key}={value!r}: expected {BENCH_KEYS[key].allowed}")
            own[key] = int(value)
        else:
            rest.append(a)
    if not any(a.startswith("task=") for a in rest):
        rest.insert(0, "task=cartpole-swingup")
    out = {
        "machine": machine(),
        "matmul_peak_gflops": {
            "float32": matmul_peak_gflops(torch.float32), "bfloat16": matmul_peak_gflops(torch.bfloat16)
        },
        **bench_agent(rest, repeats=own["repeats"], loop_steps=own["loop_steps"], profile=own["profile"]),
    }
    print(json.dumps(out, indent=1))
    return 0
