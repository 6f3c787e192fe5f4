#!/usr/bin/env bash
# Create the environment and run the main job: a short TD-MPC2 training run on DMControl cartpole-balance with the
# 1M-parameter model, on the CPU (or a GPU when present). See BENCHMARKS.md ("Main job") for the measured curve/time.
# Extra key=value arguments are passed on (e.g. resume=true, device=cpu, dtype=bfloat16).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.11}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q -U pip
.venv/bin/python -m pip install -q -c constraints.txt -e .
export MUJOCO_GL=${MUJOCO_GL:-egl}
# compile/dtype are "auto" by default: on a CPU the measured fast path (BENCHMARKS.md), torch.compile plus bf16
# autocast where the CPU has bf16 matmul instructions; on a GPU float32 eager. Arguments given to this script come
# last and win, e.g. compile=false dtype=float32.
exec .venv/bin/tdmpc2 train task=cartpole-balance model_size=1 steps=6000 \
    eval_freq=1000 eval_episodes=1 exp_name=quickstart "$@"
