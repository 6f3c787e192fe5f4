"""Offline training on a dataset larger than its memory: writes a synthetic mt30-shaped dataset in the memory-mapped
layout of ``tdmpc2 dataset convert/export``, trains on it for a few updates in a child process and reports that
process's peak resident memory against the dataset's size on disk; the dataset is deleted afterwards.

    OMP_NUM_THREADS=1 python benchmarks/dataset_memory.py --gb 6 --steps 3

The rows have mt30's shapes (501 steps, obs padded to 24 and actions to 6, float32) and valid values: random in each
task's own dims, zero in the padded ones, tasks cycling over the set's 30. It also measures a second
training start without a current ``check.json`` (the full value check then runs at load) and one with the whole
dataset in the page cache beforehand.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from tdmpc2 import datasets as D


def write_synthetic(out: Path, gb: float, seed: int = 0) -> D.DatasetCheck:
    """About ``gb`` GB of mt30-shaped rows into a dataset at ``out``, one block at a time (memory: a few blocks).
    A base block of random episodes is written again and again with its rewards shifted, so generating is cheap
    next to the disk writes; every block still passes the writer's full check."""
    facts = D.set_facts("mt30")
    steps, rows_per_block = 501, 512
    rng = np.random.default_rng(seed)
    tasks = np.arange(rows_per_block) % len(facts.tasks)
    n = rows_per_block * steps
    obs = np.zeros((rows_per_block, steps, facts.obs_dim), np.float32)
    action = np.zeros((rows_per_block, steps, facts.action_dim), np.float32)
    for i, t in enumerate(tasks):
        obs[i, :, :facts.obs_dims[t]] = rng.standard_normal((steps, facts.obs_dims[t]))
        action[i, 1:, :facts.action_dims[t]] = rng.uniform(-1, 1, (steps - 1, facts.action_dims[t]))
    reward = rng.uniform(0, 1, (rows_per_block, steps)).astype(np.float32)
    reward[:, 0] = 0
    base = {"obs": obs.reshape(n, -1), "action": action.reshape(n, -1), "reward": reward.reshape(n),
            "terminated": np.zeros(n, np.float32), "task": np.repeat(tasks, steps).astype(np.int16)}
    bytes_per_row = sum(v.itemsize * (v.size // n) for v in base.values()) + 8  # + row_episode
    blocks = max(1, round(gb * 1e9 / (bytes_per_row * n)))
    writer = D.DatasetWriter(out, facts, overwrite=True)
    lens = np.full(rows_per_block, steps, np.int64)
    try:
        for b in range(blocks):
            block = dict(base, reward=base["reward"] + np.float32(b % 7) * 0.01)
            writer.add(block, lens, "synthetic", b * rows_per_block)
        return writer.close([{"kind": "synthetic", "path": str(out), "seed": seed}])
    except BaseException:
        writer.abort()
        raise


def evict(path: Path) -> None:
    """Drop the dataset's files from the OS page cache (as for a dataset larger than the RAM, of which only a
    fraction can be cached); only these files are affected."""
    for f in path.iterdir():
        fd = os.open(f, os.O_RDONLY)
        try:
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)


def warm(path: Path) -> None:
    """Read the dataset's files once with plain reads, so that all of it sits in the page cache."""
    buf = bytearray(64 << 20)
    for f in path.iterdir():
        with open(f, "rb", buffering=0) as fh:
            while fh.readinto(buf):
                pass


def _status_kib(pid: int) -> dict[str, int]:
    out = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith(("VmRSS", "RssAnon", "RssFile")):
                name, value = line.split(":")
                out[name] = int(value.split()[0])
    return out


def train_child(data_dir: Path, work: Path, steps: int) -> dict:
    """``tdmpc2 train task=mt30 data_dir=...`` in a child process: its peak RSS (``os.wait4`` returns the resource
    usage of that one child), the peaks of its anonymous and file-backed parts (read from /proc every 50 ms) and
    its wall time."""
    cmd = [sys.executable, "-m", "tdmpc2", "train", "task=mt30", f"data_dir={data_dir}", f"steps={steps}",
           "eval_episodes=0", "model_size=1", "compile=false", "dtype=float32", "device=cpu", "progress=false",
           "save_agent=false", "save_csv=false", f"work_dir={work}"]
    work.mkdir(parents=True, exist_ok=True)
    log = work / "stdout.txt"
    peaks = {"VmRSS": 0, "RssAnon": 0, "RssFile": 0}
    t0 = time.time()
    with open(log, "w") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env={**os.environ, "OMP_NUM_THREADS": "1"})
        while True:
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            try:
                for k, v in _status_kib(proc.pid).items():
                    peaks[k] = max(peaks[k], v)
            except (FileNotFoundError, ProcessLookupError):
                pass
            time.sleep(0.05)
    wall = time.time() - t0
    text = log.read_text()
    if os.waitstatus_to_exitcode(status):
        raise RuntimeError(f"training failed ({os.waitstatus_to_exitcode(status)}):\n{text}")
    line = next((s for s in text.splitlines() if "dataset rows" in s), "")
    return {"peak_rss_gb": usage.ru_maxrss * 1024 / 1e9, "peak_anon_gb": peaks["RssAnon"] * 1024 / 1e9,
            "peak_file_mapped_gb": peaks["RssFile"] * 1024 / 1e9, "wall_s": wall, "startup_line": line}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--gb", type=float, default=6.0, help="dataset size on disk to write (GB)")
    p.add_argument("--steps", type=int, default=3, help="offline updates of each measured training run")
    p.add_argument("--dir", default=None, help="folder for the temporary dataset (default: the system temp dir)")
    p.add_argument("--keep", action="store_true", help="keep the dataset (default: deleted at the end)")
    args = p.parse_args()
    root = Path(tempfile.mkdtemp(prefix="tdmpc2-dataset-memory-", dir=args.dir))
    data = root / "mt30-synthetic"
    try:
        t0 = time.time()
        check = write_synthetic(data, args.gb)
        write_s = time.time() - t0
        disk = sum(f.stat().st_size for f in data.iterdir())
        results: dict = {
            "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "date": time.strftime("%Y-%m-%d"),
                        "python": platform.python_version()},
            "dataset": {"disk_gb": disk / 1e9, "rows": check.episodes, "steps": check.rows, "write_s": write_s},
            # the in-memory path of *.pt chunks holds obs/action/reward/terminated as float32 and task as int64
            "in_memory_gb_estimate": check.rows * ((24 + 6 + 1 + 1) * 4 + 8) / 1e9,
        }
        # 1. the data not in the page cache, as for a dataset larger than the RAM (batch_size: the set's 1024)
        evict(data)
        results["train_cold"] = train_child(data, root / "run1", args.steps)
        # 2. the same with the full value check at load (check.json removed), which reads every row once
        (data / D.CHECK_FILE).unlink()
        evict(data)
        results["train_cold_full_check"] = train_child(data, root / "run2", args.steps)
        # 3. all of it in the page cache first: sampled pages are then mapped in large runs and count in RSS as
        #    file-backed memory, which the kernel reclaims under memory pressure
        warm(data)
        results["train_warm_cache"] = train_child(data, root / "run3", args.steps)
        results["disk_over_peak_rss_cold"] = results["dataset"]["disk_gb"] / results["train_cold"]["peak_rss_gb"]
        print(json.dumps(results, indent=1))
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
