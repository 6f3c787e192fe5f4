"""Data-parallel throughput: offline training updates/s with 1 process and with 2 (``torchrun --nproc_per_node=2``,
gloo on the CPU), measured alternately in one script so that a machine loaded by other work is loaded alike for
both, and reported as ratios.

    OMP_NUM_THREADS=1 python benchmarks/ddp_throughput.py --rounds 2 --updates 150

The dataset is generated here (random values in the released mt30 chunk layout: 2 tasks x 4 rows of 501 steps,
observations and actions zero-padded as the format requires), so only the update is measured, not its data.
Each run is ``tdmpc2 train task=mt30 ...`` with ``eval_episodes=0``; its rate is taken from train.csv between
its first and last row (``elapsed_time``), which leaves out start-up (dataset loading, building the envs).
Settings per round: 1 process at ``batch_size=B``; 2 processes at B each (twice the global batch: the
data-parallel use); 2 processes at B/2 each (the same global batch as one process).
"""

from __future__ import annotations

import argparse
import csv
import os
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import torch

TASKS = {8: (5, 1), 6: (6, 1)}  # mt30 ids: cartpole-balance (obs 5, action 1), acrobot-swingup (obs 6, action 1)


def write_dataset(folder: Path, rows_per_task: int = 4, steps: int = 501) -> None:
    g = torch.Generator().manual_seed(0)
    n = rows_per_task * len(TASKS)
    obs, action = torch.zeros(n, steps, 24), torch.zeros(n, steps, 6)
    reward, task = torch.rand(n, steps, generator=g), torch.zeros(n, steps, dtype=torch.long)
    for k, (tid, (od, ad)) in enumerate(t for t in TASKS.items() for _ in range(rows_per_task)):
        obs[k, :, :od] = torch.randn(steps, od, generator=g)
        action[k, 1:, :ad] = torch.rand(steps - 1, ad, generator=g) * 2 - 1
        task[k] = tid
    torch.save({"obs": obs, "action": action, "reward": reward, "task": task}, folder / "chunk_0.pt")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run(data: Path, work: Path, procs: int, batch: int, updates: int, size: int) -> float:
    """Updates per second of one run (steady state, from its train.csv)."""
    args = ["task=mt30", f"data_dir={data}", f"work_dir={work}", f"steps={updates}", "eval_freq=10",
            "eval_episodes=0", f"batch_size={batch}", f"model_size={size}", "compile=false", "dtype=float32",
            "device=cpu", "progress=false", "save_agent=false"]
    if procs == 1:
        cmd = [sys.executable, "-m", "tdmpc2", "train", *args]
    else:
        torchrun = str(Path(sys.executable).with_name("torchrun"))
        cmd = [torchrun, f"--nproc_per_node={procs}", f"--master_port={free_port()}", "-m", "tdmpc2", "train", *args]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    subprocess.run(cmd, check=True, capture_output=True, text=True, env=env)
    with open(work / "train.csv") as f:
        rows = list(csv.DictReader(f))
    first, last = rows[0], rows[-1]
    return (int(last["iteration"]) - int(first["iteration"])) / (float(last["elapsed_time"])
                                                                 - float(first["elapsed_time"]))


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--updates", type=int, default=150)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--model-size", type=int, default=1)
    a = p.parse_args()
    B = a.batch_size
    settings = [(1, B), (2, B), (2, B // 2)]
    rates: dict[tuple[int, int], list[float]] = {s: [] for s in settings}
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "data"
        data.mkdir()
        write_dataset(data)
        for r in range(a.rounds):
            for procs, batch in settings:  # interleaved: every round measures all three
                work = Path(tmp) / f"run-{r}-{procs}-{batch}"
                rates[(procs, batch)].append(run(data, work, procs, batch, a.updates, a.model_size))
                print(f"round {r}: {procs} process(es) x batch {batch}: {rates[(procs, batch)][-1]:.2f} updates/s",
                      file=sys.stderr, flush=True)
    base = rates[(1, B)]
    print(f"| processes x batch per rank | global batch | updates/s (per round) | ratio to 1 x {B} (per round) "
          f"| slices/s ratio |")
    print("|---|---|---|---|---|")
    for procs, batch in settings:
        rs = rates[(procs, batch)]
        ratios = [x / b for x, b in zip(rs, base, strict=True)]
        print(f"| {procs} x {batch} | {procs * batch} | {', '.join(f'{x:.2f}' for x in rs)} | "
              f"{', '.join(f'{x:.2f}' for x in ratios)} | "
              f"{', '.join(f'{x * procs * batch / B:.2f}' for x in ratios)} |")


if __name__ == "__main__":
    main()
