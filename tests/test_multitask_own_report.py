"""The own-runs multitask benchmark's report (benchmarks/multitask_own.py --report-only) from hand-written run
folders: per-task rows, normalized scores and the finetune/scratch comparison at common frames."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _run(folder: Path, task: str, eval_rows: list[str], header: str = "step,agent_step,episode_reward") -> Path:
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps({"task": task}))
    (folder / "eval.csv").write_text("\n".join([header, *eval_rows]) + "\n")
    return folder


def test_report_from_hand_written_runs(tmp_path):
    a = _run(tmp_path / "a", "cartpole-swingup", ["0,0,30.0", "20000,10000,650.0"])
    b = _run(tmp_path / "b", "mw-drawer-open", ["0,0,10.0,0.0", "20000,10000,400.0,1.0"],
             header="step,agent_step,episode_reward,episode_success")
    work = tmp_path / "work"
    (work / "offline").mkdir(parents=True)
    (work / "offline" / "eval.csv").write_text(
        "iteration,normalized_score,episode_reward+cartpole-swingup,episode_success+cartpole-swingup,"
        "episode_reward+mw-drawer-open,episode_success+mw-drawer-open,elapsed_time\n"
        "0,1.0,10.0,0.0,5.0,0.0,1\n"
        "500,65.0,500.0,0.0,300.0,0.8,9\n")
    _run(work / "finetune", "reacher-easy", ["0,0,100.0", "10000,5000,600.0", "20000,10000,900.0"])
    # a resumed scratch run evaluates at the first episode end after 20,000 frames
    _run(work / "scratch", "reacher-easy", ["0,0,80.0", "20264,10132,700.0", "40000,20000,950.0"])
    cmd = [sys.executable, str(ROOT / "benchmarks" / "multitask_own.py"), "--work", str(work), "--runs", f"{a},{b}",
           "--held-back", "reacher-easy", "--report-only"]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    report = json.loads((work / "report.json").read_text())
    assert report["task_set"] == "set:cartpole-swingup,mw-drawer-open" and report["offline_updates"] == 500
    rows = {r["task"]: r for r in report["tasks"]}
    # DMControl: return / 10; Meta-World: success x 100 (the paper's normalized score)
    assert rows["cartpole-swingup"] == {"task": "cartpole-swingup", "single_frames": 20000, "single_return": 650.0,
                                        "single_score": 65.0, "multitask_return": 500.0, "multitask_score": 50.0}
    assert rows["mw-drawer-open"]["single_score"] == 100.0 and rows["mw-drawer-open"]["multitask_score"] == 80.0
    assert report["single_normalized_score"] == (65.0 + 100.0) / 2
    assert report["multitask_normalized_score"] == 65.0  # as the offline run logged it
    # each finetuning point beside the scratch point nearest in frames, within one episode (none near 10,000)
    assert report["finetune"] == [{"frames": 0, "finetune": 100.0, "scratch_frames": 0, "scratch": 80.0},
                                  {"frames": 20000, "finetune": 900.0, "scratch_frames": 20264, "scratch": 700.0}]
    md = (work / "report.md").read_text()
    assert "| cartpole-swingup | 20,000 | 650.0 | 500.0 | 65.0 | 50.0 |" in md
    assert "| 20,000 | 900.0 | 700.0 (20,264) |" in md


def test_held_back_task_must_not_be_in_the_set(tmp_path):
    a = _run(tmp_path / "a", "cartpole-swingup", ["0,0,30.0"])
    cmd = [sys.executable, str(ROOT / "benchmarks" / "multitask_own.py"), "--work", str(tmp_path / "w"), "--runs",
           str(a), "--held-back", "cartpole-swingup", "--report-only"]
    done = subprocess.run(cmd, capture_output=True, text=True)
    assert done.returncode != 0 and "held-back task cartpole-swingup is one of the runs' tasks" in done.stderr
