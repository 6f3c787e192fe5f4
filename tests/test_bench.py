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


def test_bench_profiles_plan_and_update_ops():
    r = bench_agent(["task=cartpole-balance", *tiny_overrides()], repeats=1, profile=20)
    for part in ("plan", "update"):
        ops = r["profile"][part]
        assert 0 < len(ops) <= 20
        assert all(op["ms_per_call"] > 0 and 0 < op["share"] <= 1 for op in ops)
        assert [op["ms_per_call"] for op in ops] == sorted((op["ms_per_call"] for op in ops), reverse=True)
    # The update multiplies matrices (forward and backward): matrix products are among its costliest ops (with
    # this tiny model the eager path's small ops weigh about as much).
    assert any(("mm" in op["op"]) or ("linear" in op["op"]) for op in r["profile"]["update"])
    assert "profile" not in bench_agent(["task=cartpole-balance", *tiny_overrides()], repeats=1)


def test_bench_rejects_a_bad_value_of_its_own_keys():
    from tdmpc2.bench import main
    from tdmpc2.config import ConfigError

    with pytest.raises(ConfigError, match="profile='x'"):
        main(["task=cartpole-balance", "profile=x"])
    with pytest.raises(ConfigError, match="repeats='0'"):
        main(["task=cartpole-balance", "repeats=0"])
