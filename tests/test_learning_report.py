"""The learning-parity report (benchmarks/learning.py): pass rule and table rows from small hand-written CSVs."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import ClassVar

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def learning():
    spec = importlib.util.spec_from_file_location("learning_bench", ROOT / "benchmarks" / "learning.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


PUBLISHED = [790.0, 868.0, 861.0]  # threshold 0.9 x 790 = 711


@pytest.mark.parametrize(("ours", "expected"), [
    ({1: 712.0}, "pass"),                 # seed 1 alone, above 711
    ({1: 711.0}, "pass"),                 # at the threshold
    ({1: 700.0}, "pending"),              # seed 1 short: seed 2 decides
    ({1: 700.0, 2: 730.0}, "pass"),       # mean 715
    ({1: 700.0, 2: 720.0}, "fail"),       # mean 710
    ({1: None}, "pending"),               # not at 100k frames yet
    ({1: 900.0, 2: 100.0}, "pass"),       # seed 1 passes on its own; seed 2 is not needed
])
def test_verdict_returns(learning, ours, expected):
    assert learning.verdict("cartpole-swingup", ours, PUBLISHED) == expected


def test_verdict_success_rate(learning):
    # Meta-World: a success rate of 0.8, whatever the published seeds reached
    assert learning.pass_threshold("mw-drawer-open", [1.0, 1.0, 1.0]) == 0.8
    assert learning.verdict("mw-drawer-open", {1: 0.8}, [1.0, 1.0, 1.0]) == "pass"
    assert learning.verdict("mw-drawer-open", {1: 0.7, 2: 0.8}, [1.0, 1.0, 1.0]) == "fail"
    assert learning.verdict("mw-drawer-open", {1: 0.7, 2: 1.0}, [1.0, 1.0, 1.0]) == "pass"


def test_every_panel_command_is_a_valid_configuration(learning, tmp_path):
    """A panel run must not fail at start-up after hours of waiting for its turn: each command's keys make a valid
    configuration (the env is not built here)."""
    from tdmpc2.config import parse_overrides

    for task, model_size, obs in learning.PANEL:
        cmd = learning.parity_command(task, model_size, obs, 1, tmp_path)
        assert cmd[1:4] == ["-m", "tdmpc2", "train"]
        cfg = parse_overrides(cmd[4:])
        assert (cfg.task, cfg.model_size, cfg.obs, cfg.steps) == (task, model_size, obs, 50_000)


def test_pixels_need_the_encoders_width_as_latent_dim():
    from tdmpc2.config import ConfigError, parse_overrides

    with pytest.raises(ConfigError, match=r"latent_dim=128, the model_size=1 preset's\). The paper's pixel runs use "
                       r"the default 5M model"):
        parse_overrides(["task=finger-spin", "obs=rgb", "model_size=1"])
    assert parse_overrides(["task=finger-spin", "obs=rgb", "model_size=5"]).latent_dim == 512


def test_parse_entry(learning):
    assert learning.parse_entry("walker-run") == ("walker-run", 1, "state")
    assert learning.parse_entry("walker-run:5") == ("walker-run", 5, "state")
    assert learning.parse_entry("finger-spin:1:rgb") == ("finger-spin", 1, "rgb")


def _write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def test_parity_rows_from_csv(learning, tmp_path, monkeypatch):
    ref = tmp_path / "reference"
    _write(ref / "tdmpc2" / "cartpole-swingup.csv",
           "step,reward,seed\n0,1,1\n100000,790,1\n0,2,2\n100000,868,2\n0,3,3\n100000,861,3\n")
    _write(ref / "tdmpc2" / "walker-run.csv", "step,reward,seed\n0,1,1\n100000,700,1\n")
    monkeypatch.setattr(learning, "REFERENCE", ref)
    out = tmp_path / "parity"
    header = "step,agent_step,episode_reward,episode_success,elapsed_time,eval_episodes\n"
    # cartpole-swingup: seed 1 at 700 (short of 711), seed 2 at 730 -> mean 715 passes
    _write(out / "cartpole-swingup" / "1" / "1" / "eval.csv",
           header + "0,0,30,0,10,3\n10000,5000,200,0,600,3\n100000,50000,700,0,7200,10\n")
    _write(out / "cartpole-swingup" / "1" / "2" / "eval.csv",
           header + "0,0,25,0,10,3\n100000,50000,730,0,7000,10\n")
    # the training row of the one agent step taken after the last evaluation, before the stop
    _write(out / "cartpole-swingup" / "1" / "1" / "train.csv", "step,episode_reward,elapsed_time\n100002,5,7300\n")
    # walker-run model_size=1: still running at 20k frames
    _write(out / "walker-run" / "1" / "1" / "eval.csv", header + "0,0,30,0,10,3\n20000,10000,300,0,900,3\n")
    rows = {(r["task"], r["model_size"], r["obs"], r["seed"]): r for r in learning.parity_rows(out)}
    a, b = rows[("cartpole-swingup", 1, "state", 1)], rows[("cartpole-swingup", 1, "state", 2)]
    assert (a["final"], a["final_episodes"], b["final"]) == (700.0, 10, 730.0)
    assert (a["frames"], a["elapsed"]) == (100_000, 7300.0)  # a complete run has reached the panel's frames
    assert a["published"] == [790.0, 868.0, 861.0]
    assert a["verdict"] == b["verdict"] == "pass"
    w = rows[("walker-run", 1, "state", 1)]
    assert (w["final"], w["frames"], w["verdict"], w["started"]) == (None, 20_000, "pending", True)
    assert not rows[("walker-run", 5, "state", 1)]["started"]
    assert rows[("reacher-easy", 1, "state", 1)]["verdict"] == "n/a"  # no published curve in this reference dir
    assert learning.result_cell(w) == "running (last evaluation 300 at 20,000 frames)"
    assert learning.result_cell(a) == "pass" and learning.result_cell(rows[("walker-run", 5, "state", 1)]) == \
        "not started"


def test_run_speed_is_the_median_after_the_pretraining_episode(learning, tmp_path):
    # Meta-World-like: 100-step episodes, seed phase 1,000 steps; the episode with the pretraining burst is slow
    rows = ["agent_step,num_updates,agent_steps_per_second"]
    rows += [f"{100 * i},0,500" for i in range(1, 11)]  # seed phase: random actions, no updates
    rows += ["1100,1100,0.2", "1200,1200,2.0", "1300,1300,3.0", "1400,1400,2.5"]
    _write(tmp_path / "train.csv", "\n".join(rows) + "\n")
    assert learning.run_speed(tmp_path) == 2.5
    _write(tmp_path / "train.csv", "\n".join(rows[:11]) + "\n")
    assert learning.run_speed(tmp_path) is None  # no episode after the pretraining one yet


class FakeKids:
    """stop.SideBySide without processes: every started run ends at the next wait with the code of ``codes``."""

    codes: ClassVar[dict[str, int]] = {}
    started: ClassVar[list[tuple[str, list[str], object, dict | None]]] = []

    def __init__(self, poll: float = 1.0) -> None:
        self.procs: dict[str, list[str]] = {}
        self.stopped = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        pass

    @property
    def running(self) -> set[str]:
        return set(self.procs)

    def start(self, key, cmd, log=None, env=None) -> None:
        FakeKids.started.append((key, cmd, log, env))
        self.procs[key] = cmd

    def wait(self):
        done = [(k, FakeKids.codes.get(k, 0)) for k in self.procs]
        self.procs.clear()
        return done


@pytest.fixture
def fake_kids(monkeypatch):
    import tdmpc2.stop

    FakeKids.codes, FakeKids.started = {}, []
    monkeypatch.setattr(tdmpc2.stop, "SideBySide", FakeKids)
    return FakeKids


def _parity_args(out: Path, runs: list[str], seeds=None, jobs: int = 1):
    import argparse

    return argparse.Namespace(runs=runs, seeds=seeds, out=str(out), overrides=[], jobs=jobs)


HEADER = "step,agent_step,episode_reward,episode_success,elapsed_time,eval_episodes\n"


def test_parity_skips_a_finished_run_and_resumes_the_others(learning, tmp_path, fake_kids, capsys):
    """A finished run keeps no checkpoint, so its command would start it over: the runner skips it."""
    _write(tmp_path / "cartpole-swingup" / "1" / "1" / "eval.csv", HEADER + "0,0,30,0,10,3\n100000,50000,800,0,9,10\n")
    _write(tmp_path / "reacher-easy" / "1" / "1" / "eval.csv", HEADER + "0,0,30,0,10,3\n")  # running
    learning.parity(_parity_args(tmp_path, ["cartpole-swingup", "reacher-easy"], seeds=[1]))
    assert [c[1][4] for c in fake_kids.started] == ["task=reacher-easy"]
    assert fake_kids.started[0][2] is None  # one run at a time: its output on the console
    assert "complete (evaluated at 100,000 frames), skipped" in capsys.readouterr().out
    assert not (tmp_path / "cartpole-swingup" / "1" / "1" / "machine.jsonl").exists()
    import json

    facts = json.loads((tmp_path / "reacher-easy" / "1" / "1" / "machine.jsonl").read_text())
    assert facts["from_agent_step"] == 0  # no checkpoint: a fresh start
    assert facts["numerics"]["dtype"] in ("float32", "bfloat16")
    assert facts["matmul_gflops"] > 0  # the machine's measured matrix-product rate, to compare wall times


def test_run_numerics_names_each_part_of_a_run_continued_elsewhere(learning):
    """machine.jsonl has one line per start; the results page says which numerics trained which part."""
    old_avx2 = {"cpu": "x", "cores": 2, "isa": ["avx2"]}  # written before numerics were recorded: inferred
    bf16 = {"cpu": "y", "cores": 2, "isa": ["avx2", "avx512f", "avx512_bf16"],
            "numerics": {"compile": True, "dtype": "bfloat16", "fused_kernels": True}}
    assert learning.run_numerics([old_avx2, old_avx2]) == "float32"
    assert learning.run_numerics([old_avx2, {**bf16, "from_agent_step": 37897}]) == (
        "float32 to 37,897 agent steps, then bfloat16")
    assert learning.run_numerics([old_avx2, bf16]) == "float32, then bfloat16"  # start step unknown
    assert learning.run_numerics([{**bf16, "from_agent_step": 0}, {**old_avx2, "numerics": {"dtype": "float32"},
                                                                   "from_agent_step": 100}]) == (
        "bfloat16 to 100 agent steps, then float32")


def test_parity_runs_seed_2_only_where_seed_1_finished_short(learning, tmp_path, monkeypatch, fake_kids):
    ref = tmp_path / "reference"
    _write(ref / "tdmpc2" / "cartpole-swingup.csv", "step,reward,seed\n0,1,1\n100000,790,1\n")  # pass at 711
    _write(ref / "tdmpc2" / "cup-catch.csv", "step,reward,seed\n0,1,1\n100000,900,1\n")  # pass at 810
    monkeypatch.setattr(learning, "REFERENCE", ref)
    out = tmp_path / "parity"
    _write(out / "cartpole-swingup" / "1" / "1" / "eval.csv", HEADER + "100000,50000,700,0,9,10\n")  # short
    _write(out / "cup-catch" / "1" / "1" / "eval.csv", HEADER + "100000,50000,950,0,9,10\n")  # passes
    learning.parity(_parity_args(out, ["cartpole-swingup", "cup-catch", "reacher-easy"]))
    keys = [k for k, *_ in fake_kids.started]
    assert keys == ["cartpole-swingup/1/2", "reacher-easy/1/1"]
    assert "seed=2" in fake_kids.started[0][1]


def test_parity_jobs_start_runs_in_progress_first_side_by_side(learning, tmp_path, fake_kids, monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    _write(tmp_path / "cup-catch" / "1" / "1" / "models" / "checkpoint.pt", "")  # in progress
    learning.parity(_parity_args(tmp_path, ["reacher-easy", "finger-spin", "cup-catch"], seeds=[1], jobs=2))
    started = fake_kids.started
    assert [k for k, *_ in started] == ["cup-catch/1/1", "reacher-easy/1/1", "finger-spin/1/1"]
    assert started[0][2] == tmp_path / "cup-catch" / "1" / "1" / "train.log"  # side by side: output to files
    import os

    assert started[0][3]["OMP_NUM_THREADS"] == str(max(1, (os.cpu_count() or 1) // 2))


def test_parity_leaves_a_run_held_elsewhere_and_goes_on_after_a_failure(learning, tmp_path, fake_kids, capsys):
    from tdmpc2.runs import RunLock

    held = RunLock(tmp_path / "reacher-easy" / "1" / "1")  # another process training it
    fake_kids.codes = {"cup-catch/1/1": 1}
    try:
        with pytest.raises(SystemExit, match="failed: cup-catch/1/1"):
            learning.parity(_parity_args(tmp_path, ["reacher-easy", "cup-catch", "finger-spin"], seeds=[1], jobs=2))
    finally:
        held.release()
    assert [k for k, *_ in fake_kids.started] == ["cup-catch/1/1", "finger-spin/1/1"]
    out = capsys.readouterr().out
    assert "reacher-easy/1/1: another process is training it, left to it" in out
    assert "cup-catch/1/1: failed with exit code 1 (see its train.log)" in out


def test_signals_figure_draws_each_runs_training_log(learning, tmp_path):
    pytest.importorskip("matplotlib")
    run = tmp_path / "walker-run" / "1" / "1"
    keys = [k for k, _ in learning.SIGNALS]
    _write(run / "train.csv", "step,num_updates," + ",".join(keys) + "\n"
           + "\n".join(f"{5000 + 1000 * i},{2500 + 500 * i}," + ",".join(str(0.1 * (i + 1)) for _ in keys)
                       for i in range(4)) + "\n")
    row = {"dir": run, "model_size": 1, "seed": 1}
    path = tmp_path / "walker-run-signals.png"
    assert learning._plot_signals("walker-run", [row], path) and path.stat().st_size > 0
    assert not learning._plot_signals("walker-run", [{**row, "dir": tmp_path / "none"}], tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()


def test_eval_spread_is_read_where_logged_and_drawn(learning, tmp_path):
    """eval.csv of earlier versions has no per-episode spread; newer rows do, and the curve plot draws it."""
    header = "step,agent_step,episode_reward,episode_success,eval_episodes,episode_reward_min,episode_reward_max\n"
    path = tmp_path / "eval.csv"
    _write(path, header + "0,0,30,0,3,,\n10000,5000,400,0,3,150,560\n")
    evals = learning.read_eval(path, "reward")
    assert evals == {0: (30.0, 3, None), 10_000: (400.0, 3, (150.0, 560.0))}
    assert learning.read_eval(path, "success")[10_000] == (0.0, 3, None)  # successes have no spread column
    pytest.importorskip("matplotlib")
    row = {"evals": evals, "model_size": 1, "seed": 1}
    assert learning._plot_parity("cartpole-swingup", "state", [row], tmp_path / "c.png")
    assert (tmp_path / "c.png").stat().st_size > 0


def test_parity_packs_a_pixel_runs_buffer_when_it_ends(learning, tmp_path, fake_kids, monkeypatch):
    """A pixel run that stops or ends gets `tdmpc2 buffer pack`, so its folder travels without its frames; a
    state run's buffer is small and left as it is."""
    packed = []
    monkeypatch.setattr(learning, "pack_frames", lambda work, env: packed.append(work))
    for run in ("finger-spin-rgb/5/1", "cup-catch/1/1"):
        _write(tmp_path / run / "buffer" / "obs.bin", "")
    learning.parity(_parity_args(tmp_path, ["finger-spin:5:rgb", "cup-catch"], seeds=[1]))
    assert [k for k, *_ in fake_kids.started] == ["finger-spin-rgb/5/1", "cup-catch/1/1"]
    assert packed == [tmp_path / "finger-spin-rgb" / "5" / "1"]


def test_files_lists_what_carries_each_run_and_leaves_running_ones_alone(learning, tmp_path, capsys):
    """In progress: logs, the latest checkpoint and the buffer (a packed pixel run's without obs.bin); complete: the
    final model and buffer, and the checkpoint out of git; never checkpoint.prev.pt; a run being trained is left
    out (its buffer is being written)."""
    from tdmpc2.runs import RunLock

    done = tmp_path / "cartpole-swingup" / "1" / "1"
    _write(done / "eval.csv", HEADER + "0,0,30,0,10,3\n100000,50000,800,0,9,10\n")
    pixels = tmp_path / "finger-spin-rgb" / "5" / "1"
    _write(pixels / "eval.csv", HEADER + "0,0,30,0,10,3\n")
    busy = tmp_path / "reacher-easy" / "1" / "1"
    _write(busy / "eval.csv", HEADER + "0,0,30,0,10,3\n")
    for run in (done, pixels, busy):
        for f in ("train.csv", "models/checkpoint.pt", "models/checkpoint.prev.pt", "buffer/obs.bin",
                  "buffer/action.bin", "buffer/store.json"):
            _write(run / f, "")
    _write(done / "models" / "final.pt", "")
    _write(pixels / "buffer" / "frames.json", "{}")
    hold = RunLock(busy)
    try:
        learning.files(_parity_args(tmp_path, []))
    finally:
        hold.release()
    lines = capsys.readouterr().out.splitlines()
    assert "checkpoint.prev" not in "\n".join(lines)
    done_add = next(line for line in lines if line.startswith("git add -f") and "cartpole" in line).split()[3:]
    assert done_add == [str(done / f) for f in ("eval.csv", "train.csv", "models/final.pt", "buffer/action.bin",
                                                "buffer/obs.bin", "buffer/store.json")]
    assert f"git rm -q --cached --ignore-unmatch {done / 'models' / 'checkpoint.pt'}" in lines
    pixel_add = next(line for line in lines if line.startswith("git add -f") and "finger-spin-rgb" in line).split()[3:]
    assert pixel_add == [str(pixels / f) for f in ("eval.csv", "train.csv", "models/checkpoint.pt",
                                                   "buffer/action.bin", "buffer/frames.json", "buffer/store.json")]
    assert any(line.startswith(f"# {busy}: a process is training it") for line in lines)
    assert not any("reacher-easy" in line for line in lines if line.startswith("git"))
    # tmp_path is outside any git work tree: every listed file counts as new (all empty here)
    assert lines[-1].startswith("# 12 of these files are new or changed: 0.0 MB")


def _report_args(out: Path, records: list[Path], page: Path, plots: Path):
    import argparse

    return argparse.Namespace(out=str(out), record_outs=[str(r) for r in records], page=str(page), plots=str(plots),
                              parity=True, overrides=[])


def test_record_panels_are_the_two_former_defaults_latest_first(learning):
    """The default panel (both paper-era behaviours) and two record panels, each with its folder, its settings
    given on its command lines, and a style of its own in every figure."""
    from tdmpc2.config import Config

    assert learning.PARITY_OUT == learning.DEFAULT_PANEL.out == "benchmarks/results/parity-paper-era"
    assert (Config().entropy, Config().q_dropout) == ("paper", "paper")  # the default panel gives no settings
    assert learning.DEFAULT_PANEL.settings == () and not learning.DEFAULT_PANEL.record
    second, first = learning.RECORD_PANELS
    assert (second.out, second.settings) == ("benchmarks/results/parity-entropy-paper",
                                             ("entropy=paper", "q_dropout=reference"))
    assert (first.out, first.settings) == ("benchmarks/results/parity", ("entropy=reference", "q_dropout=reference"))
    assert second.label == "entropy=paper, q_dropout=reference" and second.record and first.record
    panels = [learning.DEFAULT_PANEL, second, first]
    assert len({(p.ls, p.marker) for p in panels}) == len({p.ls for p in panels}) == 3 and panels[0].ls == "-"
    assert first.anchor == "the-first-panel-entropyreference-q_dropoutreference"
    assert second.anchor == "the-second-panel-entropypaper-q_dropoutreference"


def test_results_page_shows_the_default_panel_then_each_record_panel(learning, tmp_path, monkeypatch):
    """The default panel (entropy=paper, q_dropout=paper) first, with its runs in progress; then each record panel
    in its own section, with its table, machines and commands (its settings after ``--``); their runs stopped short
    are worded as such, never as running or pending."""
    import re

    ref = tmp_path / "reference"
    _write(ref / "tdmpc2" / "finger-turn-easy.csv", "step,reward,seed\n0,1,1\n100000,482,1\n")  # pass at 434
    _write(ref / "tdmpc2-pixels" / "finger-spin.csv", "step,reward,seed\n0,1,1\n100000,979,1\n")  # pass at 881
    _write(ref / "tdmpc2" / "mw-drawer-open.csv", "step,success,seed\n0,0,1\n100000,1,1\n")  # pass at 0.8
    for task in ("cup-catch", "cartpole-swingup"):
        _write(ref / "tdmpc2" / f"{task}.csv", "step,reward,seed\n0,1,1\n100000,900,1\n")  # pass at 810
    monkeypatch.setattr(learning, "REFERENCE", ref)
    monkeypatch.setattr(learning, "_pyplot", lambda: None)  # no figures: the tables are what is tested
    out, second, first = tmp_path / "paper-era", tmp_path / "entropy-paper", tmp_path / "parity"
    _write(out / "finger-turn-easy" / "1" / "1" / "eval.csv", HEADER + "0,0,30,0,10,3\n20000,10000,300,0,900,3\n")
    _write(out / "cup-catch" / "1" / "1" / "machine.jsonl", '{"cpu": "x", "cores": 2, "isa": ["avx2"]}\n')  # begun
    # the second panel: two runs stopped short of 100k frames
    _write(second / "mw-drawer-open" / "1" / "1" / "eval.csv", HEADER + "0,0,235,0,10,3\n40000,20000,1668,0.33,9,3\n")
    _write(second / "mw-drawer-open" / "1" / "1" / "train.csv", "step,episode_reward,elapsed_time\n41402,1700,9500\n")
    _write(second / "mw-drawer-open" / "1" / "1" / "machine.jsonl", '{"cpu": "y", "cores": 2, "isa": ["avx2"]}\n')
    _write(second / "finger-turn-easy" / "1" / "1" / "eval.csv", HEADER + "0,0,47,0,10,3\n10000,5000,333,0,99,3\n")
    # the first panel
    _write(first / "finger-turn-easy" / "1" / "1" / "eval.csv", HEADER + "0,0,30,0,10,3\n100000,50000,390.7,0,9,10\n")
    _write(first / "finger-spin-rgb" / "5" / "1" / "eval.csv", HEADER + "0,0,30,0,10,3\n40202,20101,985,0,9,3\n")
    _write(first / "finger-spin-rgb" / "5" / "1" / "train.csv", "step,episode_reward,elapsed_time\n40418,191,9000\n")
    page = tmp_path / "docs" / "results.md"
    learning.parity_report(_report_args(out, [second, first], page, tmp_path / "docs" / "results"))
    text = page.read_text()
    p2, p1 = learning.RECORD_PANELS
    default, rest = text.split(f"## {p2.heading}\n", 1)
    second_part, rest = rest.split(f"## {p1.heading}\n", 1)
    first_part = rest.split("## Findings", 1)[0]
    assert "| finger-turn-easy | state | 1 | 1 | - | 20,000 | 482 | 434 | running (last evaluation 300 at 20,000 " \
        "frames) |" in default
    assert "| cup-catch | state | 1 | 1 | - | 0 | 900 | 810 | running (no evaluation yet) |" in default
    assert "Machines: x, 2 cores, avx2." in default
    assert "| mw-drawer-open | state | 1 | 1 | - | 41,402 | 1.00 | 0.80 | stopped at 41,402 frames (not continued; " \
        "last evaluation 0.33 at 40,000 frames) |" in second_part
    assert "| finger-turn-easy | state | 1 | 1 | - | 10,000 | 482 | 434 | stopped at 10,000 frames" in second_part
    assert "| cartpole-swingup | state | 1 | 1 | - | 0 | 900 | 810 | not run |" in second_part
    assert "Machines: y, 2 cores, avx2." in second_part and "Machines: -." in first_part
    assert "| finger-turn-easy | state | 1 | 1 | 391 | 100,000 | 482 | 434 | short; seed 2 not run |" in first_part
    assert "| finger-spin | rgb | 5 | 1 | - | 40,418 | 979 | 881 | stopped at 40,418 frames (not continued; last " \
        "evaluation 985 at 40,202 frames) |" in first_part
    for part in (second_part, first_part):
        rows = [line for line in part.splitlines() if line.startswith("| ") and "---" not in line][1:]
        assert rows and not any(w in line for line in rows for w in ("running", "pending", "not started"))
    # each record panel's commands: its folder, and its settings after --
    for part, folder, settings, runs in (
            (second_part, second, "entropy=paper q_dropout=reference",
             ["finger-turn-easy --seeds 1", "mw-drawer-open --seeds 1"]),  # in the panel's order
            (first_part, first, "entropy=reference q_dropout=reference",
             ["finger-turn-easy --seeds 2", "finger-spin:5:rgb --seeds 1"])):
        commands = [line for line in part.splitlines() if line.startswith("python benchmarks/learning.py parity")]
        assert commands == [f"python benchmarks/learning.py parity {run} --out {folder.as_posix()} -- {settings}"
                            for run in runs]
        assert f"`{folder.as_posix()}/<task>[-rgb]/<model_size>/<seed>/`" in part
    assert "OMP_NUM_THREADS=1 python benchmarks/learning.py parity walker-run:5 --seeds 1\n" in text  # default out
    assert f"`{out.as_posix()}/<task>[-rgb]/<model_size>/<seed>/`" in text
    assert f"--out {second.as_posix()} -- entropy=paper q_dropout=reference" in text.split("## Findings")[1]
    # every link within the page leads to one of its headings
    anchors = {learning.anchor(h) for h in re.findall(r"^#+ (.+)$", text, flags=re.M)}
    links = set(re.findall(r"\]\(#([^)]+)\)", text))
    assert {"findings", p1.anchor, p2.anchor} <= links <= anchors
    for word in ("session", "issue"):  # the page is about the software and its measurements
        assert word not in text.lower()


def test_results_page_without_record_folders(learning, tmp_path, monkeypatch):
    """A record panel whose folder is missing gets its section with no rows; a wrong number of folders is refused."""
    monkeypatch.setattr(learning, "_pyplot", lambda: None)
    page = tmp_path / "results.md"
    learning.parity_report(_report_args(tmp_path / "a", [tmp_path / "b", tmp_path / "c"], page, tmp_path / "p"))
    text = page.read_text()
    assert text.count("(no runs found)") == 2
    assert "parity <task>[:<model_size>[:<obs>]] --seeds <seed> --out " + (tmp_path / "c").as_posix() in text
    with pytest.raises(SystemExit, match="--record-outs: 2 folders"):
        learning.parity_report(_report_args(tmp_path / "a", [tmp_path / "b"], page, tmp_path / "p"))


@pytest.mark.parametrize("which", [0, 1])
def test_record_panel_command_gives_its_settings_to_tdmpc2_train(learning, monkeypatch, which):
    """The printed command for a run of a record panel reaches ``parity`` with its folder and, after ``--``, the
    settings that its ``tdmpc2 train`` command then sets (a fresh run would otherwise take the defaults)."""
    import shlex
    import sys

    from tdmpc2.config import parse_overrides

    panel = learning.RECORD_PANELS[which]
    got = []
    monkeypatch.setattr(learning, "parity", got.append)
    cmd = learning.record_command("finger-turn-easy", 2, panel)
    monkeypatch.setattr(sys, "argv", shlex.split(cmd)[1:])
    learning.main()
    (args,) = got
    assert (args.runs, args.seeds, args.out, args.overrides) == (["finger-turn-easy"], [2], panel.out,
                                                               list(panel.settings))
    train = learning.parity_command("finger-turn-easy", 1, "state", 2, Path(args.out)) + args.overrides
    cfg = parse_overrides(train[4:])
    assert [f"entropy={cfg.entropy}", f"q_dropout={cfg.q_dropout}"] == list(panel.settings)
    first = learning.RECORD_PANELS[-1]  # the default of record_command: the first panel
    assert learning.record_command("cup-catch", 1) == learning.record_command("cup-catch", 1, first)


def test_report_takes_the_record_panels_folders_in_order(learning, monkeypatch):
    import sys

    got = []
    monkeypatch.setattr(learning, "parity_report", got.append)
    monkeypatch.setattr(sys, "argv", ["learning.py", "report", "--parity"])
    learning.main()
    assert (got[0].out, got[0].record_outs) == (learning.PARITY_OUT, [p.out for p in learning.RECORD_PANELS])
    monkeypatch.setattr(sys, "argv", ["learning.py", "report", "--parity", "--record-outs", "x", "y"])
    learning.main()
    assert got[1].record_outs == ["x", "y"]


def test_each_panel_is_drawn_in_its_own_style(learning, tmp_path):
    second, first = learning.RECORD_PANELS
    assert learning.line_style({"model_size": 1, "seed": 1}) == "-"  # the default panel
    assert learning.line_style({"model_size": 1, "seed": 1, "panel": first}) == "--"
    assert learning.line_style({"model_size": 1, "seed": 1, "panel": second}) == "-."
    assert learning.run_label({"model_size": 5, "seed": 1, "panel": first}).startswith(
        "entropy=reference, q_dropout=reference")
    assert learning.run_label({"model_size": 5, "seed": 1, "panel": second}).startswith(
        "entropy=paper, q_dropout=reference")
    assert learning.run_label({"model_size": 5, "seed": 1}).startswith("entropy=paper, q_dropout=paper")
    for name in ("first", "second", "paper"):
        _write(tmp_path / name / "cup-catch" / "1" / "1" / "eval.csv", HEADER + "0,0,30,0,10,3\n")
    rows = (learning.parity_rows(tmp_path / "first", first) + learning.parity_rows(tmp_path / "second", second)
            + learning.parity_rows(tmp_path / "paper"))
    styles = {(r["dir"].parents[2].name, r["task"]): (learning.line_style(r), learning.run_marker(r))
              for r in rows if r["evals"]}
    assert styles == {("first", "cup-catch"): ("--", "^"), ("second", "cup-catch"): ("-.", "s"),
                      ("paper", "cup-catch"): ("-", "o")}
    assert {r["record"] for r in rows if r["panel"] is not learning.DEFAULT_PANEL} == {True}
    pytest.importorskip("matplotlib")
    drawn = [r for r in rows if r["evals"]]
    assert learning._plot_parity("cup-catch", "state", drawn, tmp_path / "c.png")
