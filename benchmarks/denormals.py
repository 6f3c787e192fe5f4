"""Flushing denormals (``torch.set_flush_denormal``) against keeping them: ms per planning call and per update of a
trained state run's checkpoint (its task, model size and settings), on its own replay observations, alternating the two
settings in one process.

    OMP_NUM_THREADS=1 python benchmarks/denormals.py benchmarks/results/parity-paper-era/mw-drawer-open/1/1 8
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from diagnose import load_agent, stored  # one way of loading a run, shared with diagnose.py

from tdmpc2.agent import Batch


def main(run: str, repeats: int) -> None:
    # The run's model (its task, model size and settings) on the fast path this machine resolves to (the measured
    # default), not the numerics it was trained with.
    agent, cfg = load_agent(Path(run), None, numerics="default")
    fields, episodes, frames = stored(Path(run))
    if frames != 1:
        raise SystemExit(f"{run}: a state run is needed (pixel rows are frame stacks rebuilt per episode)")
    end = max(first + rows for _, first, rows in episodes)  # the rows written (the files may be preallocated)
    obs = torch.from_numpy(np.array(fields["obs"][:end], dtype=np.float32))
    n, action_dim = obs.shape[0], agent.spec.action_dim
    H, B = cfg.horizon, cfg.batch_size
    gen = torch.Generator().manual_seed(0)

    def plan() -> None:
        agent.act(obs[1000:1001], t0=False)

    def update() -> None:
        idx = torch.randint(0, n - H - 1, (1, B), generator=gen) + torch.arange(H + 1).view(H + 1, 1)
        batch = Batch(obs=obs[idx], action=torch.rand(H, B, action_dim) * 2 - 1,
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
