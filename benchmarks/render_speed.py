"""Speed of pixel observations: agent steps/s of ``env.step`` with obs=rgb (two physics steps and one 64x64 render
per agent step) under ``render=reference`` and ``render=fast``, the median over repeats.

    MUJOCO_GL=egl OMP_NUM_THREADS=1 python benchmarks/render_speed.py [task=finger-spin] [steps=200] [repeats=5]
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

from tdmpc2.config import parse_overrides
from tdmpc2.envs import make_env


def steps_per_second(task: str, render: str, steps: int, repeats: int) -> dict:
    """Median agent steps/s of ``steps`` random-action env.step calls, over ``repeats`` timed runs."""
    env, _ = make_env(parse_overrides([f"task={task}", "obs=rgb", f"render={render}"]))
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    for _ in range(10):  # warm-up: GL context, first frames
        env.step(rng.uniform(-1, 1, env.action_space.shape))
    rates = []
    for r in range(repeats):
        env.reset(seed=r)
        t = time.perf_counter()
        for _ in range(steps):
            env.step(rng.uniform(-1, 1, env.action_space.shape))
        rates.append(steps / (time.perf_counter() - t))
    env.close()
    return {"render": render, "agent_steps_per_s": statistics.median(rates), "runs": [round(x, 1) for x in rates]}


def main(argv: list[str]) -> None:
    opts = {"task": "finger-spin", "steps": "200", "repeats": "5", **dict(a.split("=", 1) for a in argv)}
    task, steps, repeats = opts["task"], int(opts["steps"]), int(opts["repeats"])
    out = {"task": task, "MUJOCO_GL": os.environ["MUJOCO_GL"], "steps": steps, "repeats": repeats,
           "results": [steps_per_second(task, r, steps, repeats) for r in ("reference", "fast")]}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main(sys.argv[1:])
