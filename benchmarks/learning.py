"""Learning benchmark: train on tasks for a budget of environment frames, then compare with the published curves.

Usage::

    python benchmarks/learning.py run --tasks cartpole-balance cup-catch --frames 100000 --seeds 1 \
        --out benchmarks/results/cpu -- model_size=1 eval_episodes=2 eval_freq=2500
    python benchmarks/learning.py report --out benchmarks/results/cpu
    python benchmarks/learning.py compare benchmarks/results/cpu benchmarks/results/cpu-fast [--plot DIR]

``run`` trains each (task, seed) with ``tdmpc2 train`` (extra ``key=value`` after ``--``) into
``<out>/<task>/<seed>/`` (resumable: rerun the same command). ``report`` writes ``<out>/summary.md`` (our last
evaluation beside the reference TD-MPC2 seeds at the same number of frames) and ``<out>/<task>.png`` (our curve
over the reference curves of TD-MPC2, TD-MPC, SAC and DreamerV3).
"""

from __future__ import annotations

import argparse
import csv
import itertools
import subprocess
import sys
from pathlib import Path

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
            # frames -> agent steps: every paper DMControl/Meta-World/ManiSkill task uses action repeat 2
            repeat = 1 if task.startswith(("myo-", "gym/")) else 2
            cmd = [sys.executable, "-m", "tdmpc2", "train", f"task={task}", f"seed={seed}",
                   f"steps={args.frames // repeat}", f"work_dir={work}", "resume=true", "save_buffer=true",
                   *args.overrides]
            print("$", " ".join(cmd), flush=True)
            subprocess.run(cmd, check=True)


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
    rep = sub.add_parser("report")
    rep.add_argument("--out", default="benchmarks/results/cpu")
    cmp = sub.add_parser("compare", help="two result directories side by side at common frames")
    cmp.add_argument("a")
    cmp.add_argument("b")
    cmp.add_argument("--plot", help="also write <task>.png with both settings' seeds into this directory")
    args = p.parse_args(argv)
    args.overrides = overrides
    {"run": run, "report": report, "compare": compare}[args.command](args)


if __name__ == "__main__":
    main()
