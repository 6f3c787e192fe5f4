r"""Learning benchmark: train on tasks for a budget of environment frames, then compare with the published curves.

Usage::

    python benchmarks/learning.py run --tasks cartpole-balance cup-catch --frames 100000 --seeds 1 \
        --out benchmarks/results/cpu -- model_size=1 eval_episodes=2 eval_freq=2500
    python benchmarks/learning.py report --out benchmarks/results/cpu
    python benchmarks/learning.py compare benchmarks/results/cpu benchmarks/results/cpu-fast [--plot DIR]
    python benchmarks/learning.py parity --jobs 2          # the learning-parity panel, two runs at a time
    python benchmarks/learning.py report --parity          # its results page, docs/results.md

``run`` trains each (task, seed) with ``tdmpc2 train`` (extra ``key=value`` after ``--``) into
``<out>/<task>/<seed>/`` (resumable: rerun the same command). ``report`` writes ``<out>/summary.md`` (our last
evaluation beside the reference TD-MPC2 seeds at the same number of frames) and ``<out>/<task>.png`` (our curve
over the reference curves of TD-MPC2, TD-MPC, SAC and DreamerV3).
"""

from __future__ import annotations

import argparse
import csv
import itertools
import sys
from pathlib import Path
from typing import NamedTuple

from tdmpc2.stop import run_in_turn

REFERENCE = Path(__file__).resolve().parents[1].parent / "shared" / "reference" / "results"


def read_curve(path: Path, key: str = "reward") -> dict[int, list[tuple[int, float]]]:
    """{seed: [(frames, value), ...]} from a reference CSV (step,reward|success,seed)."""
    out: dict[int, list[tuple[int, float]]] = {}
    with open(path) as f:
        for row in csv.DictReader(f):
            value = float(row.get(key, row.get("success", "nan")))
            out.setdefault(int(row["seed"]), []).append((int(float(row["step"])), value))
    return {s: sorted(v) for s, v in out.items()}


def interp(curve: list[tuple[int, float]], x: int) -> float:
    if x <= curve[0][0]:
        return curve[0][1]
    for (x0, y0), (x1, y1) in itertools.pairwise(curve):
        if x0 <= x <= x1:
            return y0 + (y1 - y0) * (x - x0) / max(x1 - x0, 1)
    return curve[-1][1]


def run(args: argparse.Namespace) -> None:
    for task in args.tasks:
        for seed in args.seeds:
            work = Path(args.out) / task / str(seed)
            repeat = action_repeat(task)  # frames -> agent steps
            cmd = [sys.executable, "-m", "tdmpc2", "train", f"task={task}", f"seed={seed}",
                   f"steps={args.frames // repeat}", f"work_dir={work}", "resume=true", "save_buffer=true",
                   *args.overrides]
            print("$", " ".join(cmd), flush=True)
            run_in_turn(cmd)


# The learning-parity panel: (task, model_size, obs). Each runs to 100k environment frames with the paper's
# hyperparameters and the default (fast) numerics; PARITY_PROTOCOL evaluates with 3 episodes every 10k frames and
# with 10 episodes (the published curves' protocol) at the final point. The pixel run uses the 5M model, as the
# published pixel curves do: the conv encoder outputs 512 features, which the 1M preset's latent_dim (128) cannot
# take, in the reference as here.
PANEL = [
    ("cartpole-swingup", 1, "state"), ("reacher-easy", 1, "state"), ("cup-catch", 1, "state"),
    ("finger-spin", 1, "state"), ("pendulum-swingup", 1, "state"), ("finger-turn-easy", 1, "state"),
    ("walker-run", 1, "state"), ("walker-run", 5, "state"), ("mw-drawer-open", 1, "state"),
    ("finger-spin", 5, "rgb"),
    # Beyond the ten: reacher-easy with the 5M model of the published curves, to tell the 1M model's planning
    # failure on this task (results page, Findings) from a bug.
    ("reacher-easy", 5, "state"),
]
PARITY_FRAMES = 100_000
# The panel under the default configuration (entropy=paper, q_dropout=paper: the paper-era code's behaviour in both).
PARITY_OUT = "benchmarks/results/parity-paper-era"


class Panel(NamedTuple):
    """One run of the parity panel under one configuration: the default one, or a record of a former default,
    kept where it ran and not continued (its runs keep their recorded settings when resumed).

    ``out``: its folder; ``label``: its settings in short (legends, headings); ``settings``: the ``key=value`` its
    command lines give after ``--`` (none for the default panel: the defaults); ``what``: what differs, in plain
    words; ``name``: how the page calls it; ``ls``, ``marker``, ``style``: how its runs are drawn, and those
    words; ``record``: a record panel (its rows say where a run stopped rather than that it is running)."""

    out: str
    label: str
    settings: tuple[str, ...]
    what: str
    name: str
    ls: str
    marker: str
    style: str
    record: bool = True

    @property
    def heading(self) -> str:
        return f"The {self.name}: {self.label}"

    @property
    def anchor(self) -> str:
        return anchor(self.heading)

    @property
    def code(self) -> str:
        """Its settings as the page writes them: ``label`` with each ``key=value`` as code."""
        return ", ".join(f"`{s.strip()}`" for s in self.label.split(","))


DEFAULT_PANEL = Panel(
    PARITY_OUT, "entropy=paper, q_dropout=paper", (),
    "the paper-era code's entropy term in the policy loss, and Q dropout in every Q evaluation, the TD targets and "
    "planning included", "default panel", "-", "o", "solid lines, filled circles", record=False)
# The record panels, latest first: each ran under a former default and stays where it ran.
RECORD_PANELS = [
    Panel("benchmarks/results/parity-entropy-paper", "entropy=paper, q_dropout=reference",
          ("entropy=paper", "q_dropout=reference"),
          "the paper-era code's entropy term, but Q dropout only in the value and policy losses (the current "
          "reference code's), not in the TD targets or planning", "second panel", "-.", "s",
          "dash-dotted lines, open squares"),
    Panel("benchmarks/results/parity", "entropy=reference, q_dropout=reference",
          ("entropy=reference", "q_dropout=reference"),
          "the current reference code's entropy term and its Q dropout (in the value and policy losses only)",
          "first panel", "--", "^", "dashed lines, open triangles"),
]


def anchor(heading: str) -> str:
    """The link target GitHub gives a markdown heading: lower case, spaces to hyphens, other punctuation dropped."""
    import re

    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


PARITY_PROTOCOL = ["eval_freq=5000", "eval_episodes=3", "final_eval_episodes=10", "checkpoint_freq=2500"]


def action_repeat(task: str) -> int:
    """Every paper DMControl/Meta-World/ManiSkill task uses action repeat 2; MyoSuite and Gymnasium 1."""
    return 1 if task.startswith(("myo-", "gym/")) else 2


def parity_dir(out: Path, task: str, model_size: int, obs: str, seed: int) -> Path:
    return out / (task + ("-rgb" if obs == "rgb" else "")) / str(model_size) / str(seed)


def parity_command(task: str, model_size: int, obs: str, seed: int, out: Path, python: str = "python") -> list[str]:
    """The ``tdmpc2 train`` command of one panel run (resumable: the same command continues it)."""
    return [python, "-m", "tdmpc2", "train", f"task={task}", f"model_size={model_size}", f"obs={obs}",
            f"seed={seed}", f"steps={PARITY_FRAMES // action_repeat(task)}", *PARITY_PROTOCOL,
            f"work_dir={parity_dir(out, task, model_size, obs, seed)}", "resume=true", "save_buffer=true",
            "progress=false"]


def parse_entry(name: str) -> tuple[str, int, str]:
    """``task[:model_size[:obs]]`` -> (task, model_size, obs); e.g. ``walker-run:5``, ``finger-spin:1:rgb``."""
    parts = name.split(":")
    task, model_size, obs = (parts + ["1", "state"][len(parts) - 1:])[:3]
    return task, int(model_size), obs


def machine_facts(work: Path | None = None) -> dict:
    """What a reader needs to compare wall times and numerics: CPU model, cores, vector extensions, torch version,
    date, the CPU default fast path's resolved numerics here (``numerics``: compile, dtype, fused_kernels: they
    follow the CPU, so a run resumed on another machine can change them), and with ``work`` the agent step its
    checkpoint resumes from (``from_agent_step``, 0 for a fresh start); ``matmul_gflops``: :func:`matmul_gflops`."""
    import datetime
    import os
    import platform

    import torch

    from tdmpc2.agent import resolve_fast_path
    from tdmpc2.config import Config

    flags: set[str] = set()
    model = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
            elif line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    isa = [f for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16") if f in flags]
    fast = resolve_fast_path(Config(), torch.device("cpu"))
    facts = {"date": datetime.datetime.now().isoformat(timespec="seconds"), "cpu": model, "cores": os.cpu_count(),
             "isa": isa, "torch": torch.__version__, "omp_threads": os.environ.get("OMP_NUM_THREADS"),
             "numerics": {"compile": fast.compile, "dtype": fast.dtype, "fused_kernels": fast.fused_kernels},
             "matmul_gflops": matmul_gflops()}
    if work is not None:
        facts["from_agent_step"] = checkpoint_step(work)
    return facts


def matmul_gflops(seconds: float = 1.0) -> float:
    """float32 GFLOP/s of one thread on a (512, 384) x (384, 384) matrix product, the 1M model's typical shape,
    measured for about ``seconds`` when a run (re)starts. Machines called alike (e.g. "AMD EPYC, 2 cores") differ
    several-fold in it, as do the same machine's cores when other work shares them (two vCPUs may be one
    physical core): it explains a run's agent steps/s. Other processes running at the time lower it."""
    import time

    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        a, b = torch.randn(512, 384), torch.randn(384, 384)
        for _ in range(3):
            a @ b
        n, t0 = 0, time.perf_counter()
        while (elapsed := time.perf_counter() - t0) < seconds:
            a @ b
            n += 1
        return round(2 * 512 * 384 * 384 * n / elapsed / 1e9, 1)
    finally:
        torch.set_num_threads(threads)


def checkpoint_step(work: Path) -> int:
    """The agent step a run's resume checkpoint holds (0: none, a fresh start)."""
    import torch

    from tdmpc2.checkpoint import checkpoint_exists

    path = work / "models" / "checkpoint.pt"
    if not checkpoint_exists(path):
        return 0
    try:
        state = torch.load(path, map_location="cpu", mmap=True, weights_only=False)
        return int(state["trainer"]["step"])
    except Exception:  # unreadable or another layout: the trainer itself says what is wrong when it resumes
        return 0


def run_numerics(lines: list[dict]) -> str:
    """The numerics a run trained with, from its ``machine.jsonl`` (one line per start), e.g.
    ``float32 to 37,897 agent steps, then bfloat16``. Lines written before ``numerics`` was recorded are read by
    the rule the CPU default follows (bfloat16 where the CPU has bf16 instructions, else float32)."""
    segments: list[tuple[str, int | None]] = []
    for m in lines:
        numerics = m.get("numerics")
        if numerics is None:
            dtype = "bfloat16" if {"avx512_bf16", "amx_bf16"} & set(m.get("isa", [])) else "float32"
        else:
            dtype = numerics["dtype"]
        if not segments or segments[-1][0] != dtype:
            segments.append((dtype, m.get("from_agent_step")))
    parts = []
    for i, (dtype, _) in enumerate(segments):
        if i + 1 < len(segments):
            start = segments[i + 1][1]
            parts.append(f"{dtype} to {start:,} agent steps" if start is not None else dtype)
        else:
            parts.append(("then " if parts else "") + dtype)
    return ", ".join(parts) or "-"


def parity(args: argparse.Namespace) -> None:
    """Run panel entries given as task[:model_size[:obs]] (none given: the whole panel), up to ``--jobs`` at once.

    Each run is a resumable ``tdmpc2 train`` command; a run already evaluated at 100k frames is skipped, runs with
    a checkpoint (in progress) go first, then the others in the order given. Seeds: those of ``--seeds``, or by
    the pass rule seed 1 and, once seed 1 has finished short of the pass line, seed 2. A run another process is
    training (its folder's lock is held) is left to it. Every start or resume appends the machine's facts to
    ``machine.jsonl`` in the run directory. With ``--jobs`` above 1 each run's output goes to ``train.log`` in its
    folder and each child gets ``OMP_NUM_THREADS`` = cores / jobs unless it is set. SIGINT/SIGTERM reach every
    running child, which checkpoints; nothing new starts then, and rerunning the command continues. A pixel run that
    ends or stops gets its buffer packed (:func:`pack_frames`), so its folder can travel without its frames."""
    import json
    import os

    from tdmpc2.stop import SideBySide

    out = Path(args.out)
    entries = [parse_entry(n) for n in args.runs] if args.runs else list(PANEL)
    jobs = max(1, args.jobs)
    env = dict(os.environ)
    if jobs > 1:
        env.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // jobs)))
    said: set[str] = set()
    failed: list[str] = []
    ran: set[str] = set()  # each run starts once here (one that ended short of 100k frames is not restarted)
    folders: dict[str, Path] = {}
    codes: list[int] = []

    def say(line: str) -> None:
        if line not in said:
            said.add(line)
            print(line, flush=True)

    with SideBySide() as kids:
        while True:
            free = 0 if kids.stopped else jobs - len(kids.running)
            for key, work, cmd in next_runs(entries, args.seeds, out, ran, free, say):
                if kids.stopped:
                    break  # a stop came meanwhile: nothing new starts
                ran.add(key)
                work.mkdir(parents=True, exist_ok=True)
                with open(work / "machine.jsonl", "a") as f:
                    f.write(json.dumps(machine_facts(work)) + "\n")
                print("$", " ".join(cmd), flush=True)
                kids.start(key, [*cmd, *args.overrides], log=work / "train.log" if jobs > 1 else None, env=env)
                folders[key] = work
            if not kids.running:
                break
            for key, rc in kids.wait():
                if key.split("/")[0].endswith("-rgb") and (folders[key] / "buffer" / "obs.bin").is_file():
                    pack_frames(folders[key], env)
                codes.append(rc)
                if rc != 0 and not kids.stopped:
                    failed.append(key)
                    say(f"{key}: failed with exit code {rc}" + (" (see its train.log)" if jobs > 1 else ""))
                else:
                    say(f"{key}: {'stopped' if kids.stopped else 'ended'} (exit code {rc})")
    if kids.stopped:
        print(f"stopped ({kids.stopped}); rerun the same command to continue", flush=True)
        raise SystemExit(max(codes, default=0))
    if failed:
        raise SystemExit(f"failed: {', '.join(failed)}")


def pack_frames(work: Path, env: dict[str, str]) -> None:
    """``tdmpc2 buffer pack`` a pixel run that ended or stopped, so that its folder can be carried without its
    frames (``buffer/obs.bin``, 12 KB per agent step): a resume elsewhere renders them again. Output to train.log."""
    import subprocess

    with open(work / "train.log", "a") as log:
        rc = subprocess.call([sys.executable, "-m", "tdmpc2", "buffer", "pack", str(work)], stdout=log,
                             stderr=subprocess.STDOUT, env=env)
    print(f"{work}: buffer packed" if rc == 0 else f"{work}: buffer pack failed ({rc}, see its train.log): keep "
          "buffer/obs.bin with it", flush=True)


def run_files(work: Path, task: str, obs: str) -> tuple[list[Path], list[Path]]:
    """(paths to commit, paths to take out of git) that carry the parity run in ``work`` to another machine: its
    logs and settings; in progress its latest checkpoint and its replay buffer (a pixel run's without its frames,
    ``buffer/obs.bin``, once packed: see :func:`pack_frames`); complete its final model and buffer, its checkpoint no
    longer needed. Never ``checkpoint.prev.pt`` (the checkpoint before the latest)."""
    logs = [work / f for f in ("eval.csv", "train.csv", "config.json", "machine.jsonl") if (work / f).is_file()]
    evals = read_eval(work / "eval.csv", metric_for(task)) if (work / "eval.csv").is_file() else {}
    complete = PARITY_FRAMES in evals
    buffer = work / "buffer"
    store = sorted(p for p in buffer.iterdir() if p.is_file() and (p.suffix in (".bin", ".json"))) \
        if buffer.is_dir() else []
    if obs == "rgb" and (buffer / "frames.json").is_file():
        store = [p for p in store if p.name != "obs.bin"]
    models = work / "models"
    add, drop = list(logs), []
    if complete:
        add += [p for p in (models / "final.pt",) if p.is_file()]
        drop.append(models / "checkpoint.pt")
    else:
        add += [p for p in (models / "checkpoint.pt",) if p.is_file()]
    # The checkpoint first: it indexes the buffer rows that exist when it is written.
    return add + store, drop


def files(args: argparse.Namespace) -> None:
    """Print the git commands that commit every parity run's files (:func:`run_files`); a run that a process is
    training is left out (its buffer is being written), with a line saying so."""
    from tdmpc2.runs import RunInUseError, RunLock

    out = Path(args.out)
    listed: list[Path] = []
    for task, model_size, obs in PANEL:
        base = parity_dir(out, task, model_size, obs, 0).parent
        for work in sorted(d for d in base.iterdir() if d.is_dir()) if base.is_dir() else []:
            try:
                RunLock(work).release()
            except RunInUseError:
                print(f"# {work}: a process is training it now; stop it first (its buffer is being written)")
                continue
            if obs == "rgb" and (work / "buffer" / "obs.bin").is_file() \
                    and not (work / "buffer" / "frames.json").is_file():
                print(f"# {work}: not packed: run `tdmpc2 buffer pack {work}` first, or it travels without frames")
            add, drop = run_files(work, task, obs)
            if add:
                print("git add -f " + " ".join(map(str, add)))
            for p in drop:
                print(f"git rm -q --cached --ignore-unmatch {p}")
            listed += add
    changed = changed_files(listed)
    if changed:
        size = sum(p.stat().st_size for p in changed)
        print(f"# {len(changed)} of these files are new or changed: {size / 1e6:.1f} MB. Every commit of a changed "
              "checkpoint or buffer stores the whole file again: commit those once per stretch of training, the "
              "logs as often as you like")


def changed_files(paths: list[Path]) -> list[Path]:
    """The files among ``paths`` that are new or differ from git's HEAD (all of them outside a git work tree)."""
    import subprocess

    if not paths:
        return []
    try:
        r = subprocess.run(["git", "status", "--porcelain", "--ignored", "--untracked-files=all", "--",
                            *map(str, paths)], capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return list(paths)
    root = subprocess.run(["git", "rev-parse", "--show-toplevel"], capture_output=True, text=True).stdout.strip()
    changed = {(Path(root) / line[3:]).resolve() for line in r.stdout.splitlines() if len(line) > 3}
    return [p for p in paths if p.resolve() in changed]


def next_runs(entries: list[tuple[str, int, str]], seeds: list[int] | None, out: Path, busy: set[str], n: int,
              say=print) -> list[tuple[str, Path, list[str]]]:
    """Up to ``n`` runs to start now, as (key, run folder, command): of the ``entries``' seeds (``seeds``, or by
    the pass rule: 1, then 2 where seed 1 finished short of the pass line), not complete, not in ``busy`` (keys
    started here already) and not held by another process; those with a checkpoint first."""
    from tdmpc2.checkpoint import checkpoint_exists
    from tdmpc2.runs import RunInUseError, RunLock

    candidates = []
    for task, model_size, obs in entries:
        metric = metric_for(task)
        finals: dict[int, float | None] = {}
        for seed in seeds or [1, 2]:
            work = parity_dir(out, task, model_size, obs, seed)
            evals = read_eval(work / "eval.csv", metric) if (work / "eval.csv").is_file() else {}
            finals[seed] = evals[PARITY_FRAMES][0] if PARITY_FRAMES in evals else None
            if seeds is None and seed == 2:
                first, published = finals.get(1), published_at(task, obs)
                if first is None or not published or first >= pass_threshold(task, published):
                    continue  # seed 2 only where seed 1 finished short
            key = f"{task}{'-rgb' if obs == 'rgb' else ''}/{model_size}/{seed}"
            if finals[seed] is not None:
                # A finished run keeps no checkpoint: its command would start it again from scratch.
                say(f"{work}: complete (evaluated at {PARITY_FRAMES:,} frames), skipped")
                continue
            if key in busy:
                continue
            in_progress = checkpoint_exists(work / "models" / "checkpoint.pt")
            candidates.append((0 if in_progress else 1, len(candidates), key, work,
                               parity_command(task, model_size, obs, seed, out, sys.executable)))
    chosen = []
    for _, _, key, work, cmd in sorted(candidates, key=lambda c: c[:2]):
        if len(chosen) >= n:
            break
        try:
            RunLock(work).release()  # held by another process: it is training this run
        except RunInUseError:
            say(f"{work}: another process is training it, left to it")
            continue
        chosen.append((key, work, cmd))
    return chosen


def pass_threshold(task: str, published: list[float]) -> float:
    """A panel run passes at 0.9 x the lowest published seed (returns) or at a success rate of 0.8 (Meta-World)."""
    return 0.8 if metric_for(task) == "success" else 0.9 * min(published)


def verdict(task: str, ours: dict[int, float | None], published: list[float]) -> str:
    """The pass rule of the parity panel for one (task, model size, obs).

    ``ours``: {seed: value at 100k frames, or None while the run has not got there}. Seed 1 passes on its own;
    where it fails, the task passes if the mean of seeds 1 and 2 does. Returns ``pass``, ``fail``, or
    ``pending`` (seed 1 not finished, or seed 1 failed and seed 2 not finished)."""
    threshold = pass_threshold(task, published)
    first, second = ours.get(1), ours.get(2)
    if first is None:
        return "pending"
    if first >= threshold:
        return "pass"
    if second is None:
        return "pending"
    return "pass" if (first + second) / 2 >= threshold else "fail"


SUCCESS_PREFIXES = ("mw-", "myo-", "pick-", "stack-", "lift-", "turn-")


def metric_for(task: str) -> str:
    """The published curves report success for Meta-World, MyoSuite and ManiSkill, and return elsewhere."""
    return "success" if task.startswith(SUCCESS_PREFIXES) else "reward"


def reference_csv(algo: str, task: str) -> Path:
    """The published curve of a task. The results name MyoSuite tasks myo-hand-<x> where the task names (ours and
    the reference implementation's) are myo-<x>."""
    path = REFERENCE / algo / f"{task}.csv"
    if not path.is_file() and task.startswith("myo-"):
        path = REFERENCE / algo / f"myo-hand-{task[4:]}.csv"
    return path


def task_dirs(out: Path) -> list[tuple[str, Path]]:
    """(task, directory) for every task under ``out``; a task dir holds seed dirs with an eval.csv. Task names may
    contain a slash (gym/Hopper-v5), so the search goes one level deeper."""
    found = []
    for p in sorted(out.rglob("eval.csv")):
        task_dir = p.parent.parent
        if task_dir not in [d for _, d in found]:
            found.append((str(task_dir.relative_to(out)), task_dir))
    return found


def report(args: argparse.Namespace) -> None:
    out = Path(args.out)
    lines = ["| task | metric | seed | frames | ours (last eval) | best eval | reference TD-MPC2 seeds "
             "| within/above spread |", "|---|---|---|---|---|---|---|---|"]
    for task, task_dir in task_dirs(out):
        metric = metric_for(task)
        ref_path = reference_csv("tdmpc2", task)
        ref = read_curve(ref_path, metric) if ref_path.is_file() else {}
        curves = {}
        for seed, run in read_runs(task_dir, metric).items():
            if not run:
                continue
            pts = sorted(run.items())
            curves[seed] = pts
            frames, ours = pts[-1]
            best = max(v for _, v in pts)
            fmt = (lambda v: f"{v:.2f}") if metric == "success" else (lambda v: f"{v:.0f}")
            # The published curves have a point every 100k frames: compare only at (near) a published point;
            # a linear interpolation between 0 and 100k frames would be invented data.
            published = sorted({x for c in ref.values() for x, _ in c})
            near = [x for x in published if abs(x - frames) <= 0.05 * max(x, 1)]
            if ref and near:
                refs = [interp(c, near[0]) for c in ref.values()]
                ref_s = ", ".join(fmt(r) for r in refs) + f" (at {near[0]:,})"
                inside = "yes" if ours >= min(refs) else "no"
            elif ref:
                nxt = next((x for x in published if x > frames), None)
                refs0 = [interp(c, 0) for c in ref.values()]
                refs1 = [interp(c, nxt) for c in ref.values()] if nxt is not None else []
                ref_s = f"at 0: {', '.join(fmt(r) for r in refs0)}; at {nxt:,}: {', '.join(fmt(r) for r in refs1)}"
                inside = "not comparable yet"
            else:
                ref_s, inside = "n/a (no published curve)", "n/a"
            lines.append(f"| {task} | {metric} | {seed} | {frames:,} | {fmt(ours)} | {fmt(best)} | {ref_s} "
                         f"| {inside} |")
        _plot(task, metric, curves, out / f"{task.replace('/', '_')}.png")
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def read_eval(path: Path, metric: str) -> dict[int, tuple[float, int | None, tuple[float, float] | None]]:
    """{frames: (value, evaluation episodes, (lowest, highest) episode)} from one run's eval.csv (episodes and
    spread None where not logged; the spread only for returns)."""
    out = {}
    with open(path) as f:
        for r in csv.DictReader(f):
            episodes = r.get("eval_episodes")
            lo, hi = r.get(f"episode_{metric}_min"), r.get(f"episode_{metric}_max")
            out[int(float(r["step"]))] = (float(r[f"episode_{metric}"]), int(float(episodes)) if episodes else None,
                                          (float(lo), float(hi)) if lo and hi else None)
    return out


def run_speed(run_dir: Path) -> float | None:
    """Median agent steps/s of the run's training episodes after the seed phase (train.csv): the episodes after
    the first one with updates, which also holds the seed phase's burst of pretraining updates (whatever the
    domain's seed-phase length)."""
    import statistics

    path = run_dir / "train.csv"
    if not path.is_file():
        return None
    with open(path) as f:
        rows = [r for r in csv.DictReader(f) if r.get("agent_steps_per_second")]
    first = next((i for i, r in enumerate(rows) if int(float(r.get("num_updates") or 0)) > 0), None)
    rates = [float(r["agent_steps_per_second"]) for r in rows[first + 1:]] if first is not None else []
    return statistics.median(rates) if rates else None


def published_at(task: str, obs: str, frames: int = PARITY_FRAMES) -> list[float]:
    """The published TD-MPC2 seeds' values at ``frames`` (state or pixel curves), in seed order."""
    path = reference_csv("tdmpc2-pixels" if obs == "rgb" else "tdmpc2", task)
    if not path.is_file():
        return []
    return [interp(c, frames) for _, c in sorted(read_curve(path, metric_for(task)).items())]


def parity_rows(out: Path, panel: Panel | None = None) -> list[dict]:
    """One row per panel run directory found under ``out`` (plus a pending row for panel entries not started).
    ``panel``: the configuration ``out`` holds (default: :data:`DEFAULT_PANEL`); the rows of a record panel, kept
    and not continued, say so (:func:`result_cell`), and each panel's runs are drawn in its style
    (:func:`line_style`)."""
    import json

    panel = panel or DEFAULT_PANEL
    rows = []
    for task, model_size, obs in PANEL:
        metric = metric_for(task)
        published = published_at(task, obs)
        base = parity_dir(out, task, model_size, obs, 0).parent
        seeds = sorted(int(d.name) for d in base.iterdir() if d.is_dir() and d.name.isdigit()) if base.is_dir() else []
        ours: dict[int, float | None] = {}
        for seed in seeds or [1]:
            run_dir = parity_dir(out, task, model_size, obs, seed)
            evals = read_eval(run_dir / "eval.csv", metric) if (run_dir / "eval.csv").is_file() else {}
            final = evals.get(PARITY_FRAMES)
            ours[seed] = final[0] if final else None
            # Progress: the last row of either log (training rows come every episode, evaluations every 10k frames).
            elapsed, frames = None, max(evals, default=0)
            for log in ("eval.csv", "train.csv"):
                if (run_dir / log).is_file():
                    with open(run_dir / log) as f:
                        for r in csv.DictReader(f):
                            if r.get("elapsed_time"):
                                elapsed = max(elapsed or 0.0, float(r["elapsed_time"]))
                            frames = max(frames, int(float(r["step"])))
            if final:
                # A run stopped right after its last agent step logs one more training row (100,002 frames);
                # a complete run has reached the panel's frames, which is what the table should say.
                frames = min(frames, PARITY_FRAMES)
            machines: list[dict] = []
            if (run_dir / "machine.jsonl").is_file():
                machines = [json.loads(line) for line in (run_dir / "machine.jsonl").read_text().splitlines()
                            if line.strip()]
            rows.append({"task": task, "model_size": model_size, "obs": obs, "seed": seed, "metric": metric,
                         "dir": run_dir,
                         "evals": evals, "final": ours[seed], "final_episodes": final[1] if final else None,
                         "frames": frames, "published": published, "elapsed": elapsed,
                         "speed": run_speed(run_dir), "machines": machines,
                         # started: evaluated, or begun (a start writes machine.jsonl before the first evaluation)
                         "started": bool(evals or machines), "panel": panel, "record": panel.record,
                         "seeds": seeds or [1]})
        status = verdict(task, ours, published) if published else "n/a"
        for r in rows:
            if (r["task"], r["model_size"], r["obs"]) == (task, model_size, obs):
                r["verdict"] = status
    return rows


def _fmt(metric: str, v: float | None) -> str:
    if v is None:
        return "-"
    return f"{v:.2f}" if metric == "success" else f"{v:.0f}"


def result_cell(r: dict) -> str:
    """The results table's verdict for one run row of :func:`parity_rows`; a run still going also shows its
    latest evaluation, e.g. ``running (last evaluation 869 at 50,218 frames)``. A row of the record panel
    (``record``: not continued) says where its run stopped instead, e.g. ``short; seed 2 not run``."""
    record = r.get("record", False)
    if r["verdict"] != "pending":
        return r["verdict"]
    if not r["started"]:
        return "not run" if record else "not started"
    if r["final"] is not None:
        if not record:
            return "pending (seed 2)"
        return "short; seed 2 not finished" if 2 in r.get("seeds", []) else "short; seed 2 not run"
    if not r["evals"]:
        return "stopped before its first evaluation (not continued)" if record else "running (no evaluation yet)"
    last = max(r["evals"])
    latest = f"last evaluation {_fmt(r['metric'], r['evals'][last][0])} at {last:,} frames"
    return f"stopped at {r['frames']:,} frames (not continued; {latest})" if record else f"running ({latest})"


def parity_table(rows: list[dict]) -> list[str]:
    """The results table (markdown lines) of one panel's rows (:func:`parity_rows`)."""
    table = ["| task | obs | model size | seed | ours at 100k frames | frames reached | published TD-MPC2 seeds at "
             "100k | pass at | result | wall time | agent steps/s | numerics |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        m = r["metric"]
        pub = ", ".join(_fmt(m, v) for v in r["published"]) or "n/a"
        threshold = _fmt(m, pass_threshold(r["task"], r["published"])) if r["published"] else "-"
        wall = f"{r['elapsed'] / 3600:.1f} h" if r["elapsed"] else "-"
        speed = f"{r['speed']:.1f}" if r["speed"] else "-"
        table.append(f"| {r['task']} | {r['obs']} | {r['model_size']} | {r['seed']} | {_fmt(m, r['final'])} | "
                     f"{r['frames']:,} | {pub} | {threshold} | {result_cell(r)} | {wall} | {speed} | "
                     f"{run_numerics(r['machines']) if r['machines'] else '-'} |")
    return table


def machines_line(rows: list[dict]) -> str:
    """The machines the rows' runs trained on (from their machine.jsonl), for the line under a table."""
    machines = sorted({m["cpu"] + f", {m['cores']} cores" + (f", {'/'.join(m['isa'])}" if m.get("isa") else "")
                       for r in rows for m in r["machines"]})
    speeds = sorted(m["matmul_gflops"] for r in rows for m in r["machines"] if m.get("matmul_gflops"))
    line = "; ".join(machines) or "-"
    if speeds:
        # The same name can hide machines several times apart: the measured rate says which kind a run had.
        low, high = f"{speeds[0]:.0f}", f"{speeds[-1]:.0f}"
        line += (f" (one thread's float32 matrix-product rate at the runs' starts, `matmul_gflops` in "
                 f"machine.jsonl: {low}" + (f" to {high}" if high != low else "") + " GFLOP/s)")
    return line


def panel_entry(task: str, model_size: int, obs: str) -> str:
    """The ``parity`` argument of a panel entry: ``task[:model_size[:obs]]`` (inverse of :func:`parse_entry`)."""
    return task if (model_size, obs) == (1, "state") else f"{task}:{model_size}" + (":rgb" if obs == "rgb" else "")


def record_command(entry: str, seed: int, panel: Panel | None = None, out: str | Path | None = None) -> str:
    """The command that continues (or, for a seed not run, starts) a run of a record panel (default: the first,
    the last of :data:`RECORD_PANELS`): its folder (``out``, default the panel's), and the settings it ran with
    given explicitly after ``--``; a resumed run would keep its recorded settings anyway, a fresh one would
    otherwise take the defaults."""
    panel = panel or RECORD_PANELS[-1]
    folder = Path(out or panel.out).as_posix()
    return f"python benchmarks/learning.py parity {entry} --seeds {seed} --out {folder} -- " + " ".join(panel.settings)


def record_commands(rows: list[dict], panel: Panel, out: str | Path | None = None) -> list[str]:
    """The commands that would carry a record panel's rows (:func:`parity_rows`) on: one per run stopped short of
    the panel's frames, and one per seed 2 that the pass rule calls for (seed 1 finished short) and that was not
    run."""
    commands = []
    for r in rows:
        entry = panel_entry(r["task"], r["model_size"], r["obs"])
        if r["started"] and r["final"] is None:
            commands.append(record_command(entry, r["seed"], panel, out))
        elif r["verdict"] == "pending" and r["final"] is not None and 2 not in r["seeds"]:
            commands.append(record_command(entry, 2, panel, out))
    return list(dict.fromkeys(commands))


def record_section(panel: Panel, out: Path, rows: list[dict]) -> str:
    """The results page's section of one record panel: what differs, its table, machines and commands."""
    about = RECORD_ABOUT.get(panel.name, "")
    commands = record_commands(rows, panel, out)
    generic = (f"python benchmarks/learning.py parity <task>[:<model_size>[:<obs>]] --seeds <seed> --out "
               f"{out.as_posix()} -- {' '.join(panel.settings)}")
    return RECORD_SECTION.format(
        heading=panel.heading, code=panel.code, what=panel.what, about=f"\n\n{about}" if about else "",
        out=out.as_posix(), table="\n".join(parity_table(rows)) if rows else "(no runs found)",
        machines=machines_line(rows),
        commands="\n".join(commands) if commands else generic,
        which=("Its runs are not continued; these commands would carry them on with its settings (the runs stopped "
               "short of 100k frames, and the seeds 2 that the pass rule calls for)" if commands else
               "The command of one of its runs, with its settings"))


def panel_list(panels: list[Panel]) -> str:
    """The page's list of the panels' configurations, with a link to each record panel's section."""
    items = []
    for p in panels:
        name = f"[the {p.name}](#{p.anchor})" if p.record else f"the {p.name}"
        kind = ", a record" if p.record else ", the table below"
        items.append(f"- {name} ({p.code}{kind}): {p.what}")
    return ";\n".join(items) + "."


def wrap_long(text: str, width: int = 116) -> str:
    """Markdown ``text`` with each prose paragraph or list item that has a line over 120 characters (where
    generated text went in) filled to ``width``; tables, headings, images and code blocks as they are."""
    import re
    import textwrap

    out: list[str] = []
    block: list[str] = []

    def flush() -> None:
        if block and max(map(len, block)) > 120 and not block[0].startswith(("|", "#", "![")):
            item = block[0].startswith("- ")
            # a link's text stays on one line
            joined = re.sub(r"\[([^\]]*)\]\(", lambda m: "[" + m.group(1).replace(" ", "\0") + "](",
                            " ".join(line.strip() for line in block))
            out.append(textwrap.fill(joined, width, break_long_words=False, break_on_hyphens=False,
                                     subsequent_indent="  " if item else "").replace("\0", " "))
        else:
            out.extend(block)
        block.clear()

    fenced = False
    for line in text.split("\n"):
        if line.startswith("```"):
            flush()
            fenced = not fenced
            out.append(line)
        elif fenced:
            out.append(line)
        elif not line.strip():
            flush()
            out.append(line)
        else:
            if line.startswith("- "):
                flush()
            block.append(line)
    flush()
    return "\n".join(out)


def parity_report(args: argparse.Namespace) -> None:
    """Write the results page (``--page``, default docs/results.md) and one plot per task (``--plots``): the
    default panel (``--out``), then each record panel of :data:`RECORD_PANELS` (folders: ``--record-outs``, in
    that order)."""
    out, page, plots = Path(args.out), Path(args.page), Path(args.plots)
    rows = parity_rows(out)
    folders = getattr(args, "record_outs", None) or [p.out for p in RECORD_PANELS]
    if len(folders) != len(RECORD_PANELS):
        raise SystemExit(f"--record-outs: {len(RECORD_PANELS)} folders, one per record panel in the order "
                         + ", ".join(f"{p.name} ({p.label})" for p in RECORD_PANELS))
    # Each record panel after the default one: its table, and its runs in its style in the figures.
    records: list[tuple[Panel, Path, list[dict]]] = []
    for panel, folder in zip(RECORD_PANELS, map(Path, folders), strict=True):
        if folder.resolve() == out.resolve():
            continue
        records.append((panel, folder, parity_rows(folder, panel) if folder.is_dir() else []))
    every = rows + [r for _, _, panel_rows in records for r in panel_rows]
    plots.mkdir(parents=True, exist_ok=True)
    rel = lambda path: Path(__import__("os").path.relpath(path, page.parent)).as_posix()
    table = parity_table(rows)
    figures, signals = [], []
    for task, obs in dict.fromkeys((t, o) for t, _, o in PANEL):
        name = task + ("-rgb" if obs == "rgb" else "")
        path = plots / f"{name}.png"
        ran = [r for r in every if (r["task"], r["obs"]) == (task, obs) and r["evals"]]
        if _plot_parity(task, obs, ran, path):
            figures.append(f"![{name}]({rel(path)})")
        if _plot_signals(name, ran, plots / f"{name}-signals.png"):
            signals.append(f"![{name} training signals]({rel(plots / f'{name}-signals.png')})")
    commands = [f"OMP_NUM_THREADS=1 python benchmarks/learning.py parity {panel_entry(*e)} --seeds 1" for e in PANEL]
    example = " ".join(["tdmpc2", *parity_command("cartpole-swingup", 1, "state", 1, out)[3:]])
    panels = [DEFAULT_PANEL, *RECORD_PANELS]
    shown = {p.name: Path(f).as_posix() for p, f in zip(RECORD_PANELS, folders, strict=True)}
    first, second = (next(p for p in RECORD_PANELS if p.name == n) for n in ("first panel", "second panel"))
    text = PAGE.format(
        table="\n".join(table), figures="\n\n".join(figures) or "(no runs yet)",
        signals="\n\n".join(signals) or "(no runs yet)", machines=machines_line(rows),
        panels=panel_list(panels), default_code=DEFAULT_PANEL.code,
        styles="; ".join(f"{p.style}: the {p.name}" for p in panels),
        line_styles="; ".join(f"{p.style.split(' lines')[0]}: the {p.name}" for p in panels),
        records="\n".join(record_section(p, f, r) for p, f, r in records),
        first_out=shown[first.name], first_settings=" ".join(first.settings), first_anchor=first.anchor,
        second_out=shown[second.name], second_settings=" ".join(second.settings), second_anchor=second.anchor,
        record_command=record_command("finger-turn-easy", 2, first, shown[first.name]),
        out=out.as_posix(), commands="\n".join(commands), example=example, protocol=" ".join(PARITY_PROTOCOL))
    page.parent.mkdir(parents=True, exist_ok=True)
    page.write_text(wrap_long(text))
    print("\n".join(table))
    for panel, folder, panel_rows in records:
        if panel_rows:
            print(f"\nthe {panel.name} ({panel.label}, {folder.as_posix()}):")
            print("\n".join(parity_table(panel_rows)))


PAGE = """# Learning results

TD-MPC2 trained with this package's defaults (the paper's hyperparameters, with the paper-era code's behaviour
where the current reference code differs: the policy loss's entropy term, `entropy=paper`, and the Q-functions'
dropout in every Q evaluation, the TD targets and planning included, `q_dropout=paper`; on a CPU the default fast
numerics) against the published TD-MPC2 curves (`step` = environment frames, action repeat 2). The same panel
has run under three configurations, which differ in those two settings:

{panels}

The record panels ran under former defaults; they stay where they ran, and their runs are not continued.
A run **passes** at 100k frames when its return is at least 0.9 x the lowest published seed (Meta-World: a success
rate of at least 0.8); where seed 1 fails, seed 2 is run and the task passes if the mean of seeds 1 and 2 does.

**Protocol.** 100,000 environment frames (50,000 agent steps). Evaluation every 10k frames with 3 episodes, and at
100k frames with 10 episodes (the published curves' protocol); no exploration noise in evaluation. One run per
process with one thread (`OMP_NUM_THREADS=1`), two runs side by side on the machines below. The state runs use
the 1M model (model_size=1; walker-run also the 5M model, and reacher-easy, beyond the ten runs, to tell its 1M
shortfall from a bug) against the published curves of 5M models; the pixel
run uses the 5M model, as the published pixel curves do: the conv encoder's 512 features need latent_dim 512,
which the 1M preset does not have (nor can the reference run pixels at model_size=1).
Wall time and agent steps/s (median over training episodes after the seed phase) are those of these runs; a run
still in progress shows the frames it has reached and its wall time so far. A run stopped and continued later
(from its checkpoint, as any run can be) may continue on another machine; `numerics` says what the CPU default
fast path used in each part of a run (compile with float32, or with bfloat16 autocast where the CPU has bf16
instructions: the default follows the CPU), from the run's `machine.jsonl`.

The default panel ({default_code}):

{table}

Machines: {machines}.

## Curves

Ours (black: model_size=1; red: model_size=5; {styles}) over the published TD-MPC2 seeds (blue; pixels: the
published pixel runs) and, where published, SAC (green) and DreamerV3 (purple). The published curves have points
every 100k frames. Vertical bars on our curves span the lowest to the highest episode return of an evaluation
(where logged).

{figures}

## Training signals

What each run logged per training episode (`train.csv`), against environment frames: the training episode's
return (with exploration noise), the world model's losses (each a mean over the horizon, weighted by rho^t), the
policy's entropy term (`pi_scaled_entropy`: the one the loss uses, see `entropy=` in the README), the running
Q scale (the 5th-95th percentile range of Q that divides the policy objective), and the policy prior's spread:
its mean log_std (at most `log_std_max` = 2) and the share of its sampled actions within 1% of the bounds, and
the planner's final std at the first step (between `min_std` = 0.05 and `max_std` = 2; the scale of the
exploration noise) and the share of its final elites' score held by the policy prior's 24 trajectories (the
chance that the executed action is one of theirs). The first point after the 2,500 seed steps averages the
2,500 pretraining updates. The line style tells the panel ({line_styles}), so the prior's log_std and its share
of actions at the bounds can be compared between the configurations.

{signals}

What the world model believes about the episodes it learned from: `python benchmarks/diagnose.py <run folder>`
prints, per stored episode, the reward model's error and the value Q(z, pi(z)) against the episode's own
discounted return (bootstrapped at its last state), from the run's latest checkpoint and saved buffer (read-only,
also while the run trains). A wrong reward model, a value that does not follow the data, or data that has not
reached the rewarded states yet look different there. With `--planning SEED` it plays one evaluation episode
(reset with that seed) and compares, every `--every` steps, the planner's plan with the policy prior's own
sequence: the model's value of each and what each really returns when carried out and then handed to the prior
(on a copy of the simulator state), with the episode's return with planning and with the prior alone.

{records}
## Findings

The findings below are about the first panel's runs (`entropy=reference`, `q_dropout=reference`, in
`{first_out}/`).

**reacher-easy, seed 1 (674 at 100k frames): planning loses to the policy prior on this model.** On the same 10
initial states as its 100k-frame evaluation (`seed=339331735`, the seed that evaluation used), the finished model
scores 951.5 (754 to 995) acting with its policy prior alone, and 670.5 with planning on the float32 path (three
episodes at 0), as on the default bfloat16 path in the run (674):

```bash
tdmpc2 evaluate checkpoint=benchmarks/results/parity/reacher-easy/1/1/models/final.pt eval_episodes=10 \\
    seed=339331735 mpc=false dtype=float32 compile=false  # policy prior alone: 951.5
tdmpc2 evaluate checkpoint=benchmarks/results/parity/reacher-easy/1/1/models/final.pt eval_episodes=10 \\
    seed=339331735 dtype=float32 compile=true             # planning, float32: 670.5
```

`benchmarks/diagnose.py` on the same model: about a fifth of the last training episodes fail too (returns 0 to
94), and on them Q stays at 160-170 for the whole episode against a bootstrapped return of 29-50, while the reward
model is right (error below 0.05).

**What the planner does there.** In the first of those episodes (reset seed 339331735) the arm settles about 0.15
from the target (its radius is 0.05) and stays there, with Q at 170-180 throughout. Handed over to the policy
prior's mean at any of those states, the arm reaches the target within 3 to 4 agent steps, so Q is right about what
the prior would do from there. `diagnose.py --planning` compares, every 50 steps, the planner's plan with the
prior's own 3-step sequence: the model rates the plan at 196-197 and the prior's at 189-197, and carried out in
full, then handed to the prior, both really return 60-64 (discounted over 60 agent steps: both reach the target);
but only the plan's first action is executed, the next plan again settles for hovering, and the episode returns 0
with planning against 961 with the prior's mean alone. Planner-only changes on the three failing episodes of the
100k evaluation (reset seeds 339331735 + 0, 7, 8; one episode each, default fast path):

| planning at evaluation | returns |
|---|---|
| default (6 MPPI iterations, horizon 3) | 0, 0, 0 |
| the prior's 24 proposals from its mean instead of samples | 0, 0, 0 |
| the prior's std capped at 1 (log_std <= 0) | 0, 0, 690 |
| the min of the two Q-functions instead of their mean | 0, 0, 0 |
| Q dropout in planning too (`q_dropout=paper`, today's default; float32 fast path) | 0, 0, 813 |
| horizon 1 | 903, 588, 0 |
| **1 MPPI iteration** | **842, 835, 846** |
| no planning: the prior's samples (with its exploration noise) | 960, 969, 412 |

Over all ten episodes, one iteration gives 933.5 (840 to 979; the default 670.5, the prior alone 951.5). The less
the planner optimizes against the model, the better it does: with 6 iterations it converges on action sequences
whose predicted return beats the prior's but that keep the arm hovering, an error of the 1M world model that the
optimization finds (the planner follows the reference implementation step by step; bf16 is ruled out above, and
neither the prior's proposals nor a more pessimistic Q change it; the paper-era code's dropout masks in planning
rescue one of the three). The paper's 6 iterations stay the default;
`iterations=1` here is a diagnosis, not a fix. The 1M model has 2 Q-functions and a smaller dynamics model than the
5M model of the published curves. Seed 2 of the same 1M model reached 954.2 at 100k frames, so the task passes
by the two-seed rule (mean 814 against the pass line 774); the 5M run on this task stays a diagnostic, after the ten.

```bash
python benchmarks/diagnose.py benchmarks/results/parity/reacher-easy/1/1 --planning 339331735 --every 50
tdmpc2 evaluate checkpoint=benchmarks/results/parity/reacher-easy/1/1/models/final.pt eval_episodes=10 \\
    seed=339331735 iterations=1   # 1 MPPI iteration: 933.5 (840 to 979)
for s in 339331735 339331742 339331743; do   # Q dropout in planning: 0, 0, 813
    tdmpc2 evaluate checkpoint=benchmarks/results/parity/reacher-easy/1/1/models/final.pt eval_episodes=1 \\
        seed=$s q_dropout=paper
done
```

**finger-spin, seed 1 (874 at 100k frames, a pass): one initial state in ten where planning never starts.** Its
100k-frame evaluation has nine episodes at 955 to 987 and one at 0 (its 50k-frame evaluation had one 0 of three
too; no training episode, which plans with exploration noise, returned 0 after 10k frames). Played again on the
same ten initial states with other random numbers for the planner, the finished model scores 876.1 with the third
episode (reset seed 339331737) at 0 again: the failure belongs to that initial state, not to chance. There the
finger starts folded, away from the spinner, and stays so for the whole episode: the planner's proximal action
(median -0.84) holds that joint against the end of its range (-1.92 to -2.00 rad; the range ends at -110 degrees),
the finger never touches the spinner, and the spinner never moves. `diagnose.py --planning` (float32
eager, so not the fast path) finds the reacher-easy pattern: the model rates the plan at 176.8-177.3 and the
prior's sequence at 175.4-175.9, both carried out and handed to the prior really spin the spinner (24-76 over 60
agent steps), but replanning after each first action defers again: 0 with planning, 931 with the prior's mean
alone. Unlike reacher-easy, the full optimization pays on the other states here:

| on the ten initial states of the 100k evaluation | mean | returns |
|---|---|---|
| default (6 MPPI iterations) | 876.1 | 964, 973, **0**, 983, 975, 955, 976, 975, 978, 982 |
| the policy prior's mean alone (`mpc=false`) | 923.3 | 908 to 933 |
| 1 MPPI iteration (`iterations=1`) | 743.9 | 672 to 769 (the third: 739) |

```bash
python benchmarks/diagnose.py benchmarks/results/parity/finger-spin/1/1 \\
    --checkpoint benchmarks/results/parity/finger-spin/1/1/models/final.pt --planning 339331737
tdmpc2 evaluate checkpoint=benchmarks/results/parity/finger-spin/1/1/models/final.pt eval_episodes=10 \\
    seed=339331735   # default planning: 876.1 (the third episode 0); mpc=false: 923.3; iterations=1: 743.9
```

**finger-turn-easy, seed 1 (390.7 at 100k frames in the first panel, short of 434; 540.0 in the default panel, a
pass): each episode is all or nothing.** An episode either turns the spinner's tip into the target and holds it
there (about 1000) or never does (about 0): the 100k-frame evaluation's episodes range from 0 to 1000, and of the
last 60 training episodes (from 43k frames on) 27 are above 900 and 26 below 100 (mean 497). The published seeds'
482 to 496 are the same one-in-two. Ten such episodes give a mean whose standard deviation is about 158 at a success
rate of one half, so the pass line (0.9 x 482 = 434) is a third of a standard deviation below the published mean,
and the ten initial states drawn decide much of it: on the ten of the 100k-frame evaluation the finished model's
policy prior alone scores 290.1 (3 of 10), on 50 other initial states 477.0, so these ten were harder than most, and
planning did better than the prior on them (390.7). The first panel has no seed 2. The default panel
(`entropy=paper`, `q_dropout=paper`) trained the same seed again (`{out}/finger-turn-easy/1/1`) and passes: 540.0
over the 10 episodes at 100k frames (episodes from 0 to 1000), above the published seeds' 482 to 496; its 3-episode
points swing from 324 to 989 between 60k and 90k frames, as all-or-nothing episodes make them.

```bash
tdmpc2 evaluate checkpoint=benchmarks/results/parity/finger-turn-easy/1/1/models/final.pt eval_episodes=10 \\
    seed=339331735 mpc=false   # the prior alone on the 100k evaluation's states: 290.1
tdmpc2 evaluate checkpoint=benchmarks/results/parity/finger-turn-easy/1/1/models/final.pt eval_episodes=50 \\
    seed=12345 mpc=false       # the prior alone on 50 other states: 477.0
```

**mw-drawer-open, seed 1 (success 0.00 at 100k frames with `entropy=reference`, short of 0.8): the policy prior's
entropy term.** In the first panel every evaluation up to 100k frames has success 0.00 (returns 845 to 1069), and
from 10k frames on the training returns stay at 900 to 1040. That is the reward's caging part at its maximum (5 per
simulator step, 200 simulator steps an episode) plus its opening part's floor with the drawer shut (about 0.12 of
1): the gripper goes to the handle and stays there. The value agrees: on the last 30 stored episodes (model at 54k
frames) `diagnose.py` gives Q of 190 to 208 against bootstrapped returns of 163 to 213, the value of 10 per agent
step held for ever (10 / (1 - 0.95) = 200), with the reward model right (error below 0.3). An open drawer pays twice
that, and success needs it at its end stop: fully open, the handle is 0.0300 from the goal, and success is a
distance of at most 0.03 (the same in Meta-World v2: only the collision geoms carry mass, and they are unchanged).
The task can be done in this environment: Meta-World's scripted `SawyerDrawerOpenV3Policy` through this package's
wrapper succeeds in every episode (returns about 1350).

What differs from the published runs is the policy prior. With the former default entropy term
(`entropy=reference`, the current reference code's, in which the tanh correction cancels) the prior's log_std
climbs to its maximum (1.9 of 2 from 20k frames on) and about 95% of its sampled actions lie within 1% of the
bounds: a nearly random bang-bang policy, and its samples are what the TD targets and the planner's 24 proposals
use. The same seed with the paper-era code's term (`entropy=paper`, now the default entropy term, that of the
code the published curves date from; the same Q dropout, `q_dropout=reference`, and the same first 1,000 random
agent steps) keeps log_std near -0.3 with a third of the actions at the bounds, and learns the task (per entropy
term: evaluation success over 3 episodes and its return; the training episodes of the 10k frames before each point
that succeed, and their mean return; the prior's mean log_std and its share of actions at the bounds):

| frames | reference | its training | log_std, at bounds | paper | its training | log_std, at bounds |
|---|---|---|---|---|---|---|
| 0 | 0.00 (235) | - | - | 0.00 (235) | - | - |
| 10,000 | 0.00 (1069) | 0 of 50, 614 | 1.25, 88% | 0.67 (1096) | 0 of 50, 600 | -0.15, 52% |
| 20,000 | 0.00 (982) | 1 of 50, 968 | 1.76, 94% | 0.33 (1725) | 23 of 50, 1328 | -0.30, 36% |
| 30,000 | 0.00 (1019) | 7 of 50, 947 | 1.93, 95% | 0.67 (1519) | 22 of 50, 1449 | -0.35, 34% |

The `entropy=reference` run stays at 0.00 at every later point, 0.00 over 10 episodes at 100k frames. The
`entropy=paper` run was trained in `benchmarks/results/entropy-paper/mw-drawer-open/1/`; the second panel's
mw-drawer-open seed 1 (`{second_out}/mw-drawer-open/1/1`) continued it from its checkpoint at 30k frames, and its
table row and curve show it from there ([the second panel](#{second_anchor})). The default panel runs the same seed
afresh with both of the paper-era code's behaviours, `entropy=paper` and `q_dropout=paper`
(`{out}/mw-drawer-open/1/1`), and it learns the task: evaluation success 0.33 at 10k frames, 1.00 at every point
from 70k frames on, and 1.00 over the 10 episodes at 100k frames, as the published seeds. The commands of the three
(the first starts or continues the default panel's run; the second continues the second panel's run where it
stopped; the third is the first panel's run, complete, so the runner skips it: with another `--out` it trains
afresh with the same settings):

```bash
python benchmarks/learning.py parity mw-drawer-open --seeds 1       # the defaults: entropy=paper q_dropout=paper
python benchmarks/learning.py parity mw-drawer-open --seeds 1 --out {second_out} -- {second_settings}
python benchmarks/learning.py parity mw-drawer-open --seeds 1 --out {first_out} -- {first_settings}
python benchmarks/diagnose.py benchmarks/results/parity/mw-drawer-open/1/1 --episodes 30
```

## Reproduce

The whole default panel, two runs at a time (one process and one thread each; runs in progress first, seed 2 added
where seed 1 finishes short of its pass line, finished runs skipped, each run's output in its folder's
`train.log`):

```bash
python benchmarks/learning.py parity --jobs 2
```

Each run is resumable: the same command continues it from its last checkpoint (the replay buffer, kept in the run
folder, is part of the run's state). Ctrl-C or SIGTERM to the script stops the runs in progress at their next safe
point, with a checkpoint, and starts no further run. A run folder is held by the process training in it, so a
second runner on the same machine leaves that run alone. Results land in
`{out}/<task>[-rgb]/<model_size>/<seed>/`
(`eval.csv`, `train.csv`, `config.json`, `machine.jsonl`); this page is rebuilt by
`python benchmarks/learning.py report --parity`. To continue stopped runs on another machine through git,
`python benchmarks/learning.py files` prints the commands that commit what they need (a run's latest checkpoint
and replay buffer; a pixel run's buffer without its frames, which the resumed run renders again). One run alone:

```bash
{commands}
```

Each is `tdmpc2 train` with the panel's protocol ({protocol}), e.g.

```bash
{example}
```

A record panel's runs take its folder as `--out` (as does `files --out`) and its settings after `--`, as in the
commands of its section. A resumed run keeps the learning settings it recorded, `entropy` and `q_dropout` among
them, whatever the defaults (a run recorded before `q_dropout` existed keeps `q_dropout=reference`); a run that
starts there afresh (a seed not run yet) takes the defaults unless the settings are given after `--`, which the
runner passes on to `tdmpc2 train` (harmless for a resumed run), e.g.

```bash
{record_command}
```
"""

# One record panel's section of the results page (:func:`record_section`).
RECORD_SECTION = """## {heading}

This panel ran with {code}: {what}.{about}

Its runs' folders: `{out}/<task>[-rgb]/<model_size>/<seed>/`.

{table}

Machines: {machines}.

{which}; a resumed run keeps the settings it recorded anyway, one that starts afresh takes those given after `--`:

```bash
{commands}
```
"""

# What each record panel's section says beyond its settings, by panel name.
RECORD_ABOUT = {
    "second panel": """It ran after the first panel, once `entropy=paper` was the default and before `q_dropout` was a
setting: its runs computed the TD targets and the planner's Q values without dropout, as the current reference code
does. The paper-era code (the reference implementation's first commit, b67b21c, from which the published curves date)
drew dropout masks in every Q evaluation, the TD targets and planning included, as the default panel does. Only
mw-drawer-open (continued from the `entropy=paper` run of the [Findings](#findings) at 30k frames) and
finger-turn-easy ran, seed 1 each; both stopped before 100k frames and stay there, as a record (same protocol and pass
rule), not continued.""",
    "first panel": """It was the panel's first run, with the former default entropy term: the current reference
code's, `-A x` the pre-squash Gaussian log-prob, in which the tanh correction cancels. Its Q dropout is the current
reference code's too, as in every run recorded before the `q_dropout` setting existed. Under that entropy term
the policy prior's mean log_std sat near its maximum of 2 in most runs: over their last ten training episodes it
was 1.5 to 2.0, with 87% to 99% of the sampled actions within 1% of the bounds, in six of the nine runs that log it
(cup-catch, finger-spin and the pixel run: -1.8 to -0.3, with 34% to 55%; the dashed lines of the training signals
above). mw-drawer-open stayed at success 0.00 up to 100k frames ([Findings](#findings)). The default entropy term
is now `entropy=paper`, the term of the paper-era code (the reference implementation's first commit, b67b21c, from
which the published curves date: the same `-A x` pre-squash log-prob plus the tanh correction at weight 1): the
second panel ran with it, and the default panel runs with it and the paper-era code's Q dropout.

The first panel's runs stay where they ran, as a record (same protocol and pass rule), and are not continued:
where a seed 1 finished short of its pass line its seed 2 was not run, and the pixel run stopped before 100k
frames.""",
}


def row_panel(r: dict) -> Panel:
    """The panel of a run row (:func:`parity_rows`); the default panel where the row does not say."""
    return r.get("panel") or DEFAULT_PANEL


def line_style(r: dict) -> str:
    """How a run row (:func:`parity_rows`) is drawn: its panel's line style (solid for the default panel)."""
    return row_panel(r).ls


def run_marker(r: dict) -> str:
    """Its panel's marker: filled for the default panel, open for a record panel (:func:`_plot_parity`)."""
    return row_panel(r).marker


def run_color(r: dict) -> str:
    """The colour of a run's line: black for model_size=1, red for model_size=5 (every panel)."""
    return "black" if r["model_size"] == 1 else "tab:red"


def run_label(r: dict) -> str:
    """A run's legend entry, naming its panel's settings (its line style and marker say the same)."""
    return f"{row_panel(r).label}, model_size={r['model_size']}, seed {r['seed']}"


def _plot_parity(task: str, obs: str, rows: list[dict], path: Path) -> bool:
    """Our runs of one task (every panel, model size and seed; each panel in its style: :func:`line_style`,
    :func:`run_marker`) over the published curves up to 200k frames."""
    plt = _pyplot()
    if plt is None:
        return False
    metric = metric_for(task)
    fig, ax = plt.subplots(figsize=(6, 4))
    algos = (("tdmpc2-pixels", "tab:blue", "TD-MPC2 pixels"),) if obs == "rgb" else (
        ("tdmpc2", "tab:blue", "TD-MPC2"), ("sac", "tab:green", "SAC"), ("dreamerv3", "tab:purple", "DreamerV3"))
    for algo, color, label in algos:
        ref_path = reference_csv(algo, task)
        if not ref_path.is_file():
            continue
        for i, curve in enumerate(read_curve(ref_path, metric).values()):
            pts = [(x, y) for x, y in curve if x <= 200_000]
            ax.plot(*zip(*pts, strict=True), color=color, alpha=0.45, marker=".",
                    label=f"{label} (published)" if i == 0 else None)
    for r in rows:
        pts = sorted((x, v) for x, (v, _, _) in r["evals"].items())
        color = run_color(r)
        ax.plot(*zip(*pts, strict=True), color=color, marker=run_marker(r), ms=3.5, ls=line_style(r),
                mfc="white" if row_panel(r).record else color, label=f"ours, {run_label(r)}")
        # the lowest and highest episode of each evaluation, where eval.csv has them
        spread = sorted((x, v, lh) for x, (v, _, lh) in r["evals"].items() if lh is not None)
        if spread:
            xs, vs, lhs = zip(*spread, strict=True)
            ax.errorbar(xs, vs, yerr=[[v - lo for v, (lo, _) in zip(vs, lhs, strict=True)],
                                      [hi - v for v, (_, hi) in zip(vs, lhs, strict=True)]],
                        fmt="none", ecolor=color, alpha=0.6, capsize=2)
    ax.set_xlim(0, 205_000)
    _save(plt, fig, ax, task + (" (pixels)" if obs == "rgb" else ""),
          "success rate" if metric == "success" else "episode return", path)
    return True


SIGNALS = (("episode_reward", "training episode return"), ("consistency_loss", "consistency loss"),
           ("reward_loss", "reward loss"), ("value_loss", "value loss"),
           ("pi_scaled_entropy", "policy entropy term"), ("pi_scale", "Q scale"),
           ("pi_log_std", "policy prior: mean log_std"), ("pi_saturation", "policy prior: share of actions at +-1"),
           ("plan_std", "planner: final std of the first action"),
           ("plan_prior_share", "planner: prior's share of the elites"))


def _plot_signals(name: str, rows: list[dict], path: Path) -> bool:
    """One panel per training signal (SIGNALS) with every run of a task (each panel's in its line style:
    :func:`line_style`); False when there is nothing to draw."""
    runs = []
    for r in rows:
        train = r["dir"] / "train.csv"
        if train.is_file():
            with open(train) as f:
                runs.append((r, list(csv.DictReader(f))))
    runs = [(r, log) for r, log in runs if log]
    if not runs:
        return False
    plt = _pyplot()
    if plt is None:
        return False
    fig, axes = plt.subplots(2, 5, figsize=(17, 6))
    for ax, (key, label) in zip(axes.flat, SIGNALS, strict=True):
        if not any(log[-1].get(key) not in (None, "") for _, log in runs):
            ax.text(0.5, 0.5, "not logged by these runs\n(versions before it was added)", ha="center", va="center",
                    fontsize=8, transform=ax.transAxes)
        for r, log in runs:
            pts = [(int(float(x["step"])), float(x[key])) for x in log
                   if x.get(key) not in (None, "") and float(x.get("num_updates") or 1) > 0]
            if pts:
                ax.plot(*zip(*pts, strict=True), color=run_color(r), lw=1, ls=line_style(r), label=run_label(r))
        ax.set_title(label, fontsize=9)
        ax.tick_params(labelsize=7)
        if key.endswith("_loss"):
            ax.set_yscale("log")
    # One legend for the figure, under the panels (the line style tells the configuration: solid the default)
    legend: dict[str, object] = {}
    for ax in axes.flat:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            legend.setdefault(label, handle)
    if legend:
        fig.legend(list(legend.values()), list(legend), loc="lower center", ncol=min(4, len(legend)), fontsize=8,
                   frameon=False)
    for ax in axes[-1]:
        ax.set_xlabel("environment frames", fontsize=8)
    fig.suptitle(f"{name}: training signals", fontsize=10)
    fig.tight_layout(rect=(0, 0.07 if legend else 0, 1, 1))
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


def read_runs(task_dir: Path, metric: str) -> dict[str, dict[int, float]]:
    """{seed: {frames: value}} from every seed directory of a task."""
    runs = {}
    for seed_dir in sorted(d for d in task_dir.iterdir() if d.is_dir()):
        eval_csv = seed_dir / "eval.csv"
        if eval_csv.is_file():
            with open(eval_csv) as f:
                runs[seed_dir.name] = {int(float(r["step"])): float(r[f"episode_{metric}"]) for r in csv.DictReader(f)}
    return runs


def compare(args: argparse.Namespace) -> None:
    """Two settings side by side (e.g. float32 eager vs the fast path) at the frames both have evaluated:
    per-seed values, then mean and range over seeds; same-learning means the ranges overlap."""
    a_root, b_root = Path(args.a), Path(args.b)
    b_tasks = dict(task_dirs(b_root))
    lines = [f"| task | frames | {a_root.name}: per seed | mean | {b_root.name}: per seed | mean |",
             "|---|---|---|---|---|---|"]
    for task, a_dir in task_dirs(a_root):
        if task not in b_tasks:
            continue
        metric = metric_for(task)
        ra, rb = read_runs(a_dir, metric), read_runs(b_tasks[task], metric)
        frames = sorted(set().union(*(r.keys() for r in ra.values())) & set().union(*(r.keys() for r in rb.values())))
        for x in frames:
            va = [r[x] for r in ra.values() if x in r]
            vb = [r[x] for r in rb.values() if x in r]
            f = ".2f" if metric == "success" else ".0f"
            lines.append(f"| {task} | {x:,} | {', '.join(format(v, f) for v in va)} | {format(sum(va) / len(va), f)} | "
                         f"{', '.join(format(v, f) for v in vb)} | {format(sum(vb) / len(vb), f)} |")
        if args.plot:
            _plot_pair(task, metric, {a_root.name: ra, b_root.name: rb}, Path(args.plot) / f"{task}.png")
    print("\n".join(lines))


def _pyplot():
    """matplotlib.pyplot on the Agg backend, or None (with a note) when matplotlib is not installed."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib is not installed (pip install 'tdmpc2[plot]'); skipping plots", file=sys.stderr)
        return None
    return plt


def _save(plt, fig, ax, task: str, ylabel: str, path: Path) -> None:
    ax.set_xlabel("environment frames")
    ax.set_ylabel(ylabel)
    ax.set_title(task)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_pair(task: str, metric: str, settings: dict[str, dict[str, dict[int, float]]], path: Path) -> None:
    """Every seed of two settings on one plot (one colour per setting, thin lines per seed, thick the mean)."""
    plt = _pyplot()
    if plt is None:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6, 4))
    for (name, runs), color in zip(settings.items(), ("tab:blue", "tab:red"), strict=False):
        for i, (_seed, run) in enumerate(sorted(runs.items())):
            pts = sorted(run.items())
            ax.plot(*zip(*pts, strict=True), color=color, alpha=0.4, lw=1,
                    label=f"{name}, seeds {', '.join(sorted(runs))}" if i == 0 else None)
        frames = sorted(set().union(*(r.keys() for r in runs.values())))
        means = [(x, sum(r[x] for r in runs.values() if x in r) / sum(x in r for r in runs.values())) for x in frames]
        ax.plot(*zip(*means, strict=True), color=color, lw=2.5, label=f"{name}, mean")
    _save(plt, fig, ax, task, "success rate" if metric == "success" else "episode return (1 evaluation episode)", path)


def _plot(task: str, metric: str, curves: dict[str, list[tuple[int, float]]], path: Path) -> None:
    plt = _pyplot()
    if plt is None:
        return
    fig, ax = plt.subplots(figsize=(6, 4))
    xmax = max((p[-1][0] for p in curves.values()), default=100_000)
    for algo, color in (("tdmpc2", "tab:blue"), ("tdmpc", "tab:orange"), ("sac", "tab:green"),
                        ("dreamerv3", "tab:purple")):
        ref_path = reference_csv(algo, task)
        if not ref_path.is_file():
            continue
        for i, curve in enumerate(read_curve(ref_path, metric).values()):
            pts = [(x, y) for x, y in curve if x <= max(xmax * 1.5, 200_000)]
            ax.plot(*zip(*pts, strict=True), color=color, alpha=0.35, label=f"{algo} (published)" if i == 0 else None)
    for seed, pts in curves.items():
        ax.plot(*zip(*pts, strict=True), color="black", marker="o", label=f"ours, seed {seed}")
    _save(plt, fig, ax, task, "success rate" if metric == "success" else "episode return", path)


def main() -> None:
    argv = sys.argv[1:]
    overrides: list[str] = []
    if "--" in argv:
        i = argv.index("--")
        argv, overrides = argv[:i], argv[i + 1:]
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run")
    r.add_argument("--tasks", nargs="+", default=["cartpole-balance", "cup-catch", "reacher-easy"])
    r.add_argument("--frames", type=int, default=100_000)
    r.add_argument("--seeds", nargs="+", type=int, default=[1])
    r.add_argument("--out", default="benchmarks/results/cpu")
    par = sub.add_parser("parity", help="run learning-parity panel entries (task[:model_size[:obs]]; none: the "
                         "whole panel)")
    par.add_argument("runs", nargs="*")
    par.add_argument("--seeds", nargs="+", type=int, default=None,
                     help="default: seed 1, and seed 2 where seed 1 finished short of the pass line")
    par.add_argument("--jobs", type=int, default=1, help="runs at once (one process each; two fit two cores)")
    par.add_argument("--out", default=PARITY_OUT)
    rep = sub.add_parser("report")
    rep.add_argument("--out", default=None, help=f"results directory (default: {PARITY_OUT} with "
                     "--parity, else benchmarks/results/cpu)")
    rep.add_argument("--parity", action="store_true", help="the learning-parity panel: write the results page")
    rep.add_argument("--record-outs", nargs="+", default=[p.out for p in RECORD_PANELS], metavar="DIR",
                     help="with --parity: the record panels' folders, shown after the default one, one per record "
                     "panel in this order: " + "; ".join(f"the {p.name} ({p.label}, default {p.out})"
                                                        for p in RECORD_PANELS))
    rep.add_argument("--page", default="docs/results.md")
    rep.add_argument("--plots", default="docs/results")
    fil = sub.add_parser("files", help="print the git commands that commit the parity runs' files (logs; "
                         "checkpoint and buffer of runs in progress; final model and buffer of complete ones)")
    fil.add_argument("--out", default=PARITY_OUT)
    cmp = sub.add_parser("compare", help="two result directories side by side at common frames")
    cmp.add_argument("a")
    cmp.add_argument("b")
    cmp.add_argument("--plot", help="also write <task>.png with both settings' seeds into this directory")
    args = p.parse_args(argv)
    args.overrides = overrides
    if args.command == "report":
        if args.out is None:
            args.out = PARITY_OUT if args.parity else "benchmarks/results/cpu"
        if args.parity:
            parity_report(args)
            return
    {"run": run, "parity": parity, "report": report, "compare": compare, "files": files}[args.command](args)


if __name__ == "__main__":
    main()
