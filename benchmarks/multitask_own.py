r"""Multitask from your own runs: a dataset made of single-task runs, one multitask model trained offline on it, its
per-task scores beside the single-task agents', and finetuning on a held-back task against learning it from scratch.

    python benchmarks/multitask_own.py --work benchmarks/results/multitask-own \
        --runs benchmarks/results/parity/cartpole-swingup/1/1,benchmarks/results/parity/walker-run/1/1,... \
        --held-back reacher-easy --offline-steps 20000 --finetune-frames 20000 [--scratch DIR] [-- key=value ...]

Stages (each is a ``tdmpc2`` command; rerunning the script skips what is done and resumes what is not):

1. ``dataset``: ``tdmpc2 dataset export task=set:<the runs' tasks> runs=...`` (the runs' saved replay buffers,
   obs and actions zero-padded to the set's dims), then ``tdmpc2 dataset info``.
2. ``offline``: ``tdmpc2 train task=set:... data_dir=<dataset> steps=<offline-steps>`` (updates), evaluated per
   task at the end with ``--eval-episodes`` episodes per task.
3. ``finetune``: ``tdmpc2 train task=<held-back> finetune=<offline model>`` for ``--finetune-frames`` environment
   frames, and the same command without ``finetune=`` from scratch (or ``--scratch DIR``: an existing run of that
   task with the same seed, model size and evaluation schedule, for example its learning-parity run).

The report (``<work>/report.md`` and ``report.json``, ``<work>/finetune.png`` when matplotlib is installed) has
one row per task of the set (the single-task agent's last evaluation and its frames, the multitask model's return,
both normalized as in the paper: return / 10 on DMControl, success x 100 on Meta-World) and the held-back task's
finetuning and scratch returns at the frames both evaluated (the scratch run's nearest evaluation, within one
episode's frames). Extra ``key=value`` after ``--`` go to the offline
training command (for example ``batch_size=256``).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from tdmpc2.evaluation import has_normalized_score, normalized_score  # noqa: E402
from tdmpc2.stop import run_in_turn  # noqa: E402


def tdmpc2(*args: str) -> None:
    """One stage's command. A stop (Ctrl-C, SIGTERM) is passed on to it; once it has checkpointed, the benchmark
    ends (rerunning it resumes every stage) instead of going on to the next stage."""
    cmd = [sys.executable, "-m", "tdmpc2", *args]
    print("$", " ".join(cmd), flush=True)
    run_in_turn(cmd)


def run_task(run: Path) -> str:
    """The task of a finished (or stopped) online run, from its config.json."""
    cfg = json.loads((run / "config.json").read_text())
    return str(cfg["task"])


def read_rows(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with open(path) as f:
        return list(csv.DictReader(f))


def online_curve(run: Path) -> list[tuple[int, float, float]]:
    """[(frames, return, success), ...] of an online run's evaluations (eval.csv: step counts frames)."""
    out = []
    for r in read_rows(run / "eval.csv"):
        success = float(r["episode_success"]) if r.get("episode_success") not in (None, "") else math.nan
        out.append((int(float(r["step"])), float(r["episode_reward"]), success))
    return out


def paired(fine: list[tuple[int, float, float]], scratch: list[tuple[int, float, float]],
           tolerance: int = 1000) -> list[tuple[int, float, int, float]]:
    """[(frames, finetune return, scratch frames, scratch return), ...]: each finetuning evaluation beside the
    scratch run's evaluation nearest in frames, within ``tolerance`` frames (one DMControl episode). A run that
    was stopped and resumed evaluates at the first episode end after each multiple of eval_freq (20,264 frames
    rather than 20,000), so exact matching would drop its points."""
    out = []
    for f, r, _ in fine:
        near = min(scratch, key=lambda c: abs(c[0] - f), default=None)
        if near is not None and abs(near[0] - f) <= tolerance:
            out.append((f, r, near[0], near[1]))
    return out


def finished(run: Path) -> bool:
    return (run / "models" / "final.pt").is_file()


def score(task: str, reward: float, success: float) -> float:
    return normalized_score(task, {"episode_reward": reward, "episode_success": success})


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--work", type=Path, required=True, help="folder of the dataset, the runs and the report")
    p.add_argument("--runs", required=True, help="comma-separated single-task run folders with a saved buffer")
    p.add_argument("--held-back", required=True, help="the task to finetune on (not one of the runs' tasks)")
    p.add_argument("--model-size", type=int, default=1)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--offline-steps", type=int, default=20_000, help="offline updates")
    p.add_argument("--eval-episodes", type=int, default=10, help="per task, for the multitask model at the end")
    p.add_argument("--finetune-frames", type=int, default=20_000)
    p.add_argument("--eval-freq", type=int, default=5000, help="agent steps between finetune/scratch evaluations "
                   "(the learning-parity runs' schedule: 5000 agent steps = 10k frames)")
    p.add_argument("--finetune-eval-episodes", type=int, default=3)
    p.add_argument("--scratch", type=Path, help="an existing from-scratch run of the held-back task to compare "
                   "with, instead of training one")
    p.add_argument("--online-overrides", default="", help="space-separated key=value for the finetuning and "
                   "scratch runs (both get the same)")
    p.add_argument("--report-only", action="store_true", help="write the report from what is there")
    p.add_argument("overrides", nargs="*", help="key=value for the offline training command")
    args = p.parse_args()

    runs = [Path(r) for r in args.runs.split(",") if r]
    tasks = [run_task(r) for r in runs]
    if args.held_back in tasks:
        sys.exit(f"the held-back task {args.held_back} is one of the runs' tasks: {tasks}")
    if len(set(tasks)) != len(tasks):
        sys.exit(f"two runs of the same task: {tasks}")
    task_set = "set:" + ",".join(tasks)
    work = args.work
    dataset, offline = work / "dataset", work / "offline"
    fine, scratch = work / "finetune", (args.scratch or work / "scratch")
    repeat = 2  # DMControl / Meta-World action repeat: frames = 2 x agent steps
    fine_steps = args.finetune_frames // repeat
    online = [f"task={args.held_back}", f"model_size={args.model_size}", f"seed={args.seed}",
              f"steps={fine_steps}", f"eval_freq={args.eval_freq}", f"eval_episodes={args.finetune_eval_episodes}",
              f"final_eval_episodes={args.finetune_eval_episodes}", "resume=true", *args.online_overrides.split()]

    if not args.report_only:
        if not (dataset / "dataset.json").is_file():
            tdmpc2("dataset", "export", f"task={task_set}", f"runs={','.join(map(str, runs))}", f"out={dataset}",
                   "overwrite=true")
        tdmpc2("dataset", "info", str(dataset))
        if not finished(offline):
            tdmpc2("train", f"task={task_set}", f"data_dir={dataset}", f"model_size={args.model_size}",
                   f"seed={args.seed}", f"steps={args.offline_steps}", f"eval_freq={args.offline_steps}",
                   f"eval_episodes={args.eval_episodes}", f"work_dir={offline}", "resume=true", *args.overrides)
        if not finished(fine):
            tdmpc2("train", *online, f"finetune={offline / 'models' / 'final.pt'}", f"work_dir={fine}")
        if args.scratch is None and not finished(scratch):
            tdmpc2("train", *online, f"work_dir={scratch}")
    report(args, runs, tasks, task_set, offline, fine, scratch)


def report(args: argparse.Namespace, runs: list[Path], tasks: list[str], task_set: str, offline: Path, fine: Path,
           scratch: Path) -> None:
    evals = read_rows(offline / "eval.csv")
    last = evals[-1] if evals else {}
    rows, single_scores, multi_scores = [], [], []
    for run, task in zip(runs, tasks, strict=True):
        curve = online_curve(run)
        frames, s_ret, s_succ = curve[-1] if curve else (0, math.nan, math.nan)
        m_ret = float(last.get(f"episode_reward+{task}", "nan") or "nan")
        m_succ = float(last.get(f"episode_success+{task}", "nan") or "nan")
        s_score, m_score = score(task, s_ret, s_succ), score(task, m_ret, m_succ)
        if has_normalized_score(task):
            single_scores.append(s_score)
            multi_scores.append(m_score)
        rows.append({"task": task, "single_frames": frames, "single_return": s_ret, "single_score": s_score,
                     "multitask_return": m_ret, "multitask_score": m_score})
    fine_curve, scratch_curve = online_curve(fine), online_curve(scratch)
    common = paired(fine_curve, scratch_curve)
    summary = {
        "task_set": task_set, "held_back": args.held_back, "model_size": args.model_size, "seed": args.seed,
        "offline_updates": int(float(last["iteration"])) if last else 0,
        "eval_episodes": args.eval_episodes, "tasks": rows,
        "single_normalized_score": sum(single_scores) / len(single_scores) if single_scores else math.nan,
        "multitask_normalized_score": float(last.get("normalized_score", "nan") or "nan"),
        "finetune": [{"frames": f, "finetune": a, "scratch_frames": g, "scratch": b} for f, a, g, b in common],
        "finetune_eval_episodes": args.finetune_eval_episodes, "scratch_run": str(scratch),
    }
    args.work.mkdir(parents=True, exist_ok=True)
    (args.work / "report.json").write_text(json.dumps(summary, indent=1))
    lines = [
        f"Task set `{task_set}`, model_size={args.model_size}, seed {args.seed}; the multitask model after "
        f"{summary['offline_updates']:,} offline updates, {args.eval_episodes} evaluation episodes per task.",
        "",
        "| task | single-task agent (frames) | single-task return | multitask return | single score "
        "| multitask score |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['task']} | {r['single_frames']:,} | {r['single_return']:.1f} | {r['multitask_return']:.1f} "
                     f"| {r['single_score']:.1f} | {r['multitask_score']:.1f} |")
    lines += ["", f"Normalized score: single-task agents {summary['single_normalized_score']:.1f}, multitask model "
              f"{summary['multitask_normalized_score']:.1f}.", "",
              f"Held-back task `{args.held_back}` ({args.finetune_eval_episodes} evaluation episodes per point):", "",
              "| frames | finetuned from the multitask model | from scratch (its frames) |", "|---|---|---|"]
    lines += [f"| {f:,} | {a:.1f} | {b:.1f} ({g:,}) |" for f, a, g, b in common]
    (args.work / "report.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("(no plot: pip install 'tdmpc2[plot]')")
        return
    # the scratch run may be a longer one (a learning-parity run): draw it over the finetuning's frames only
    end = max((f for f, _, _ in fine_curve), default=0) + 1000
    scratch_shown = [c for c in scratch_curve if c[0] <= end] if fine_curve else scratch_curve
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for curve, label in ((fine_curve, "finetuned from the multitask model"), (scratch_shown, "from scratch")):
        if curve:
            ax.plot([c[0] for c in curve], [c[1] for c in curve], marker="o", label=label)
    ax.xaxis.set_major_formatter(plt.FuncFormatter(lambda x, _: f"{x / 1000:g}k"))
    ax.set_xlabel("environment frames")
    ax.set_ylabel("return")
    ax.set_title(args.held_back)
    ax.legend()
    fig.tight_layout()
    fig.savefig(args.work / "finetune.png", dpi=120)
    print("plot:", args.work / "finetune.png")


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    main()
