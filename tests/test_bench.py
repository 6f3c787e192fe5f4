"""`tdmpc2 bench` reports what it promises (shapes of the report, not timings: tests never time anything)."""

import pytest

from tdmpc2.bench import bench_agent

from .conftest import tiny_overrides


@pytest.mark.slow  # a training loop
def test_bench_reports_plan_update_flops_and_loop():
    r = bench_agent(["task=cartpole-balance", *tiny_overrides()], repeats=1, loop_steps=1000)
    for key in ("plan_ms", "update_ms", "plan_gflop", "update_gflop", "est_agent_steps_per_s",
                "loop_agent_steps_per_s", "peak_rss_mb"):
        assert r[key] > 0, key
    assert r["loop_episodes"] == 1  # episodes 1 (random) and 2 (seed-phase updates) are not timed


def test_bench_plans_for_n_envs_in_one_call():
    one = bench_agent(["task=cartpole-balance", *tiny_overrides()], repeats=1)
    two = bench_agent(["task=cartpole-balance", "num_envs=2", *tiny_overrides()], repeats=1)
    assert two["num_envs"] == 2
    # The same samples, horizon and iterations per env: twice the planning work, the same update.
    assert abs(two["plan_gflop"] / one["plan_gflop"] - 2) < 0.05
    assert two["update_gflop"] == one["update_gflop"]


def test_bench_times_multitask_models():
    r = bench_agent(["task=mt30", *tiny_overrides(batch_size=8)], repeats=1, loop_steps=1000)
    assert r["plan_ms"] > 0 and r["update_ms"] > 0 and r["update_gflop"] > 0
    assert "offline" in r["loop_note"]
