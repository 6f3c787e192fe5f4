#!/usr/bin/env bash
# Create the environment (with every extra that installs on a CPU-only Linux machine) and run the tests.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.11}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
. .venv/bin/activate
python -m pip install -q -U pip
# torch==2.13.0 is pinned (a CPU wheel here); the constraint keeps extras from pulling another build.
python -m pip install -q -c constraints.txt -e ".[dev,metaworld,myosuite,maniskill,gym,datasets,video]"
# ManiSkill needs a Vulkan device; on a CPU a private Mesa 25 lavapipe works (tests skip without it).
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
    eval "$(bash scripts/install_vulkan_cpu.sh 2>/dev/null)" || echo "no CPU Vulkan: ManiSkill tests will skip"
fi
export MUJOCO_GL=${MUJOCO_GL:-egl}
ruff check src tests benchmarks
mypy  # src/tdmpc2; configuration in pyproject.toml [tool.mypy]
# Two test processes (TEST_WORKERS), each file's tests in one of them (module fixtures are built once): much of
# the suite is compilation, simulation and subprocesses that use one core each.
python -m pytest -q -n "${TEST_WORKERS:-2}" --dist loadfile "$@"
