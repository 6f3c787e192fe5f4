"""Soak test of stopping and resuming: interrupt one training run many times at random moments with
SIGINT, SIGTERM and SIGKILL, resuming each time with the same command, then check the finished run.

    python benchmarks/soak.py --work /tmp/soak --interrupts 20 [--reference 659 891] [-- key=value ...]

The command is ``python -m tdmpc2 train <overrides> work_dir=<work> resume=true`` (default overrides: the README's
quickstart, cartpole-balance model_size=1 steps=6000 eval_freq=1000 eval_episodes=1). SIGINT and SIGTERM must end
the process with exit code 0 (a checkpoint at the next safe point); SIGKILL loses the work since the last
checkpoint. At the end the script checks that every eval_freq multiple was evaluated exactly once, that the final
checkpoint has ``steps`` updates, and that no temporary files are left, and prints the final return (inside
``--reference LO HI``, the spread of uninterrupted runs, if given). A JSON summary goes to ``<work>/soak.json``.
Each interrupt is also appended to ``<work>/interrupts.jsonl`` as it happens, and the script itself resumes: run
again on the same ``--work`` (with other waits if you like) it counts the interrupts recorded there and sends the
rest, and the summary covers them all.

When an interrupt comes is drawn per interrupt. A fraction ``--early`` of them counts its wait from the start of the
process, so it lands while the run imports, loads its checkpoint, compiles or evaluates at its first step. The others
count their wait from the run's first progress line (printed once the training loop has run for 60 s), so each of
them lets the run make progress whatever the load of the machine: a schedule in plain seconds from the start lands
every interrupt in start-up on a busy machine, and the run then never finishes.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import torch

DEFAULT = ["task=cartpole-balance", "model_size=1", "steps=6000", "eval_freq=1000", "eval_episodes=1"]
SIGNALS = {"SIGINT": signal.SIGINT, "SIGTERM": signal.SIGTERM, "SIGKILL": signal.SIGKILL}


def value(overrides: list[str], key: str, default: int) -> int:
    found = [o.split("=", 1)[1] for o in overrides if o.startswith(f"{key}=")]
    return int(float(found[-1])) if found else default


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--work", type=Path, required=True)
    p.add_argument("--interrupts", type=int, default=20)
    p.add_argument("--min-wait", type=float, default=20.0, help="seconds before an interrupt, at least")
    p.add_argument("--max-wait", type=float, default=240.0, help="seconds before an interrupt, at most")
    p.add_argument("--early", type=float, default=0.25, help="fraction of interrupts timed from the process start "
                   "(the others from the run's first progress line, so that the run moves on between them)")
    p.add_argument("--grace", type=float, default=300.0, help="seconds a SIGINT/SIGTERM'd run may take to stop")
    p.add_argument("--seed", type=int, default=0, help="seed of the interrupt schedule")
    p.add_argument("--reference", type=float, nargs=2, metavar=("LO", "HI"))
    p.add_argument("--expect-updates", type=int, help="updates of the finished run (default: steps, right when "
                   "seed_steps is at least the first episode's length, as the default seed_steps is; with a shorter "
                   "seed phase a stop mid-episode stores a partial episode and the updates can start earlier)")
    p.add_argument("overrides", nargs="*")
    args = p.parse_args()
    overrides = args.overrides or DEFAULT
    cmd = [sys.executable, "-m", "tdmpc2", "train", *overrides, f"work_dir={args.work}", "resume=true"]
    journal = args.work / "interrupts.jsonl"
    log: list[dict] = [json.loads(line) for line in journal.read_text().splitlines()] if journal.is_file() else []
    problems: list[str] = [f"interrupt {e['interrupt']}: {e['problem']}" for e in log if e.get("problem")]
    args.work.mkdir(parents=True, exist_ok=True)
    rng = random.Random(args.seed * 1000 + len(log))  # a resumed soak draws a new schedule

    def record(entry: dict) -> None:
        log.append(entry)
        with open(journal, "a") as f:
            f.write(json.dumps(entry) + "\n")

    final = args.work / "models" / "final.pt"
    for k in range(len(log), args.interrupts):
        if final.is_file():
            break  # the run ended before all interrupts were sent
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        started = time.time()
        wait = rng.uniform(args.min_wait, args.max_wait)
        name = rng.choice(list(SIGNALS))
        early = rng.random() < args.early
        # The child's stderr is read all along (a full pipe would block it); the first progress line ("step ...")
        # says the training loop has run for a while.
        lines: list[str] = []
        loop_started = threading.Event()

        def read(stream=proc.stderr, lines=lines, loop_started=loop_started) -> None:
            for line in stream:
                lines.append(line)
                if line.startswith("step "):
                    loop_started.set()

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        if not early:
            while not loop_started.wait(timeout=1.0) and proc.poll() is None:
                pass
        try:
            proc.wait(timeout=wait)
            reader.join()
            record({"interrupt": k, "signal": None, "returncode": proc.returncode, "after_s": wait,
                    "early": early})
            continue
        except subprocess.TimeoutExpired:
            pass
        proc.send_signal(SIGNALS[name])
        t0 = time.time()
        problem = None
        try:
            proc.wait(timeout=args.grace)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            problem = f"{name} did not stop the run within {args.grace:.0f} s"
        reader.join()
        err = "".join(lines)
        rc = proc.returncode
        # 130 / -15: the signal came while Python was still importing, before the run handles signals (nothing
        # to lose then); any other non-zero code is a failure.
        if problem is None and name != "SIGKILL" and rc not in (0, 130, -signal.SIGTERM):
            problem = f"{name} ended with exit code {rc}: {err[-500:]}"
        if problem:
            problems.append(f"interrupt {k}: {problem}")
        record({"interrupt": k, "signal": name, "returncode": rc, "after_s": t0 - started, "early": early,
                "wait_s": wait, "stop_s": time.time() - t0, "problem": problem})
        when = "from the start" if early else "after the first progress line"
        print(f"interrupt {k + 1}/{args.interrupts}: {name} {wait:.0f} s {when} ({t0 - started:.0f} s in all) -> "
              f"exit {rc} after {time.time() - t0:.0f} s", flush=True)
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        problems.append(f"the last run failed ({done.returncode}): {done.stderr[-1000:]}")
    steps, freq = value(overrides, "steps", 10_000_000), value(overrides, "eval_freq", 50_000)
    with open(args.work / "eval.csv") as f:
        evals = [(int(r["agent_step"]), float(r["episode_reward"])) for r in csv.DictReader(f)]
    buckets = [s // freq for s, _ in evals]
    if buckets != list(range(steps // freq + 1)):
        problems.append(f"evaluations at agent steps {[s for s, _ in evals]}: not every eval_freq multiple once")
    ckpt = torch.load(final, map_location="cpu", weights_only=False) if final.is_file() else None
    updates = ckpt["trainer"]["num_updates"] if ckpt else None
    expected = args.expect_updates if args.expect_updates is not None else steps
    if updates != expected:
        problems.append(f"final checkpoint has {updates} updates, expected {expected}")
    leftovers = [str(p) for p in args.work.rglob(".*.tmp")]
    if leftovers:
        problems.append(f"temporary files left: {leftovers}")
    final_return = evals[-1][1] if evals else None
    if args.reference and final_return is not None and not args.reference[0] <= final_return <= args.reference[1]:
        problems.append(f"final return {final_return:.1f} outside the reference spread {args.reference}")
    summary = {"command": cmd, "interrupts": log, "evals": evals, "num_updates": updates,
               "final_return": final_return, "problems": problems}
    (args.work / "soak.json").write_text(json.dumps(summary, indent=1))
    print(f"final return {final_return}; {len(problems)} problems" + "".join(f"\n  - {p}" for p in problems))
    sys.exit(1 if problems else 0)


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    main()
