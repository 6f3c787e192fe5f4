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
# On a CPU the run uses the measured fast path (BENCHMARKS.md): torch.compile, plus bf16 autocast where the CPU has
# bf16 matmul instructions (AVX512-BF16 / AMX; elsewhere bf16 is emulated and slower than float32). On a GPU it
# runs the float32 eager default. Arguments given to this script come last and win, e.g. compile=false.
FAST=$(.venv/bin/python - <<'PY'
import torch
if torch.cuda.is_available():
    print("")
else:
    try:
        bf16 = torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported()
    except AttributeError:
        bf16 = False
    print("compile=true dtype=bfloat16" if bf16 else "compile=true")
PY
)
# shellcheck disable=SC2086
exec .venv/bin/tdmpc2 train task=cartpole-balance model_size=1 steps=6000 \
    eval_freq=1000 eval_episodes=1 exp_name=quickstart $FAST "$@"
