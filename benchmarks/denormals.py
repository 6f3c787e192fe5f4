"""Flushing denormals (``torch.set_flush_denormal``) against keeping them: ms per planning call and per update of a
trained state run's checkpoint (its task and model size), on its own replay observations, alternating the two
settings in one process.

    OMP_NUM_THREADS=1 python benchmarks/denormals.py benchmarks/results/parity-paper-era/mw-drawer-open/1/1 8
"""

from __future__ import annotations

import json
import statistics
import sys
import time

import numpy as np
import torch

from tdmpc2.agent import TDMPC2, Batch
from tdmpc2.config import parse_overrides
from tdmpc2.envs import make_env


def main(run: str, repeats: int) -> None:
    saved = json.load(open(f"{run}/config.json"))
    if saved.get("obs", "state") != "state":
        raise SystemExit(f"{run}: a state run is needed (its buffer's obs.bin is read as float32 rows)")
    # The run's task and model size; numerics stay the defaults (the measured fast path), not the run's.
    cfg = parse_overrides([f"task={saved['task']}", f"model_size={saved['model_size']}"])
    _, spec = make_env(cfg)
    agent = TDMPC2(cfg, spec)
    agent.load_state_dict(torch.load(f"{run}/models/checkpoint.pt", map_location="cpu", weights_only=False)["agent"])
    dim = spec.obs_shape[0]
    raw = np.fromfile(f"{run}/buffer/obs.bin", dtype=np.float32)
    n = raw.size // dim
    obs = torch.from_numpy(raw[: n * dim].reshape(n, dim))
    H, B = cfg.horizon, cfg.batch_size
    gen = torch.Generator().manual_seed(0)

    def plan() -> None:
        agent.act(obs[1000:1001], t0=False)

    def update() -> None:
        idx = torch.randint(0, n - H - 1, (1, B), generator=gen) + torch.arange(H + 1).view(H + 1, 1)
        batch = Batch(obs=obs[idx], action=torch.rand(H, B, spec.action_dim) * 2 - 1,
                      reward=torch.rand(H, B, 1), terminated=torch.zeros(H, B, 1), task=None)
        agent.update(batch)["total_loss"].item()

    for fn in (plan, update, plan, update):  # compile and warm up
        fn()
    ms: dict[str, dict[bool, list[float]]] = {"plan": {False: [], True: []}, "update": {False: [], True: []}}
    for _ in range(repeats):
        for flush in (False, True):
            torch.set_flush_denormal(flush)
            for name, fn in (("plan", plan), ("update", update)):
                t = time.perf_counter()
                for _ in range(3):
                    fn()
                ms[name][flush].append((time.perf_counter() - t) / 3 * 1e3)
    for name, by in ms.items():
        kept, flushed = statistics.median(by[False]), statistics.median(by[True])
        print(f"{name}: denormals kept {kept:.0f} ms, flushed {flushed:.0f} ms, ratio {kept / flushed:.3f}")


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]))
