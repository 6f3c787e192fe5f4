"""Mutation testing of one core module with mutmut, against only the fast tests that cover it.

    .venv/bin/python scripts/mutation.py math               # every mutant of src/tdmpc2/math.py
    .venv/bin/python scripts/mutation.py math --survivors   # only the mutants that survived the last run
    .venv/bin/python scripts/mutation.py --list             # the modules and their covering tests

The run happens in a scratch copy of ``src/`` and ``tests/`` under ``build/mutation/<module>/`` (mutmut writes
its mutated tree to ``mutants/`` there), so the working tree is never modified and edits made elsewhere during a
run do not leak into it. The mutmut configuration ([tool.mutmut]) is written into that copy's pyproject.toml from
the table below. At the end the script prints the module's counts: killed (a test failed, timed out or crashed),
equivalent (listed in docs/mutants.md, with the reason), survived (neither) and the score
``killed / (total - equivalent)``; survivors are printed with their diffs.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MUTMUT = Path(sys.executable).parent / "mutmut"
EQUIVALENTS = ROOT / "docs" / "mutants.md"

# module -> the fast tests that exercise it (files or node ids). Files that do not exist are skipped.
MODULES: dict[str, list[str]] = {
    "math": ["tests/test_math.py", "tests/test_mutants_math.py",
             "tests/test_breakage_core.py::test_soft_ce_with_non_uniform_logits_matches_hand_computation"],
    "scale": ["tests/test_mutants_scale.py",
              "tests/test_breakage_core.py::test_running_scale_percentiles_match_numpy",
              "tests/test_breakage_core.py::test_running_scale_next_value_is_an_ema_of_the_clamped_range",
              "tests/test_breakage_core.py::test_update_moves_the_running_scale_by_the_percentile_formula"],
    "planner": ["tests/test_planner.py", "tests/test_breakage_planner.py", "tests/test_uncertainty.py",
                "tests/test_mutants_planner.py"],
    "convert": ["tests/test_mutants_convert.py",
                "tests/test_training.py::test_official_checkpoint_conversion_round_trip"],
    "checkpoint": ["tests/test_checkpoint.py", "tests/test_breakage_evaluate.py", "tests/test_mutants_checkpoint.py"],
    "buffer": ["tests/test_buffer.py", "tests/test_mutants_buffer.py"],
    "world_model": ["tests/test_world_model.py", "tests/test_breakage_core.py", "tests/test_uncertainty.py",
                    "tests/test_agent.py", "tests/test_mutants_world_model.py",
                    "tests/test_kernels.py::test_fused_next_and_reward_equals_the_two_mlps",
                    "tests/test_kernels.py::test_fused_model_uses_both_kernels"],
    "agent": ["tests/test_agent.py", "tests/test_breakage_core.py", "tests/test_uncertainty.py",
              "tests/test_checkpoint.py", "tests/test_mutants_agent.py"],
}

# mutmut's exit codes per status: everything a test noticed counts as killed.
KILLED = {"killed", "timeout", "segfault"}


def existing_tests(module: str) -> list[str]:
    return [t for t in MODULES[module] if (ROOT / t.split("::")[0]).is_file()]


def pyproject(module: str) -> str:
    tests = ", ".join(f'"{t}"' for t in existing_tests(module))
    return f"""[tool.mutmut]
source_paths = ["src"]
only_mutate = ["src/tdmpc2/{module}.py"]
pytest_add_cli_args_test_selection = [{tests}]
pytest_add_cli_args = ["-p", "no:cacheprovider", "-m", "not slow"]
# Each mutant's worker is forked from mutmut's process (the fastest way; safe here because the tests run torch
# with one thread, conftest.py). "forkserver" also works, at about twice the wall time.
process_isolation = "fork"

[tool.pytest.ini_options]
testpaths = ["tests"]
markers = ["gpu: needs CUDA", "slow: longer smoke runs"]
"""


def sync(work: Path, module: str) -> None:
    """Copy src/ and tests/ into the scratch folder (mtimes kept: mutmut uses them to see what changed)."""
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.so")
    for name in ("src", "tests"):
        shutil.copytree(ROOT / name, work / name, ignore=ignore, dirs_exist_ok=True)
    (work / "pyproject.toml").write_text(pyproject(module))


def equivalents() -> dict[str, str]:
    """Mutant name -> reason, from the tables of docs/mutants.md (rows that start with a `name` cell)."""
    out = {}
    if EQUIVALENTS.is_file():
        for line in EQUIVALENTS.read_text().splitlines():
            m = re.match(r"\|\s*`(tdmpc2\.[\w.]+__mutmut_\d+)`\s*\|(.*)\|\s*$", line)
            if m:
                out[m[1]] = m[2].split("|")[-1].strip()
    return out


def results(work: Path, env: dict[str, str]) -> dict[str, str]:
    out = subprocess.run([str(MUTMUT), "results", "--all", "true"], cwd=work, env=env, capture_output=True,
                         text=True, check=True).stdout
    return dict(re.findall(r"^\s*(tdmpc2\.\S+): (.+?)\s*$", out, flags=re.M))


def diff(work: Path, env: dict[str, str], name: str) -> str:
    out = subprocess.run([str(MUTMUT), "show", name], cwd=work, env=env, capture_output=True, text=True).stdout
    return "\n".join(line for line in out.splitlines()
                     if line[:1] in "+-" and not line.startswith(("+++", "---")))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("module", nargs="?", choices=sorted(MODULES))
    p.add_argument("--survivors", action="store_true", help="rerun only the last run's survivors (needs that run)")
    p.add_argument("--max-children", type=int, default=1, help="parallel mutant workers (default 1)")
    p.add_argument("--list", action="store_true", help="print the modules and their tests")
    args = p.parse_args(argv)
    if args.list or args.module is None:
        for module in MODULES:
            print(f"{module}: {' '.join(existing_tests(module))}")
        return 0
    module = args.module
    work = ROOT / "build" / "mutation" / module
    env = dict(os.environ, OMP_NUM_THREADS="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    equiv = equivalents()
    names: list[str] = []
    if args.survivors:
        if not (work / "mutants").is_dir():
            p.error(f"no previous run in {work}: run without --survivors first")
        names = [n for n, s in results(work, env).items() if s not in KILLED and n not in equiv]
        if not names:
            print("no survivors to rerun")
    elif work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True, exist_ok=True)
    sync(work, module)
    start = time.monotonic()
    if names or not args.survivors:
        run = subprocess.run([str(MUTMUT), "run", "--max-children", str(args.max_children), *names], cwd=work,
                             env=env, capture_output=True, text=True)
        (work / "run.log").write_text(run.stdout + run.stderr)
        if "Failed to run clean test" in run.stdout or "Traceback" in run.stderr:
            print((run.stdout + run.stderr)[-4000:])
            return 1
    wall = time.monotonic() - start
    status = results(work, env)
    killed = [n for n, s in status.items() if s in KILLED]
    equivalent = [n for n, s in status.items() if s not in KILLED and n in equiv]
    # mutmut forgets the results of every mutant whose function a new or edited test covers; a --survivors run
    # leaves those "not checked": they are reported apart, not as survivors.
    unchecked = [n for n, s in status.items() if s == "not checked"]
    survived = [n for n, s in status.items() if s not in KILLED and n not in equiv and s != "not checked"]
    stale = sorted(n for n in equiv if n.startswith(f"tdmpc2.{module}.") and status.get(n, "killed") in KILLED)
    for name in survived:
        print(f"\n{name} ({status[name]})\n{diff(work, env, name)}")
    for name in stale:
        print(f"\nnote: {name} is listed as equivalent in docs/mutants.md but was "
              f"{status.get(name, 'not generated')}: update the list")
    if unchecked:
        print(f"\nnote: {len(unchecked)} mutants were reset by mutmut (new or edited tests cover their functions) "
              f"and not rerun: run without --survivors to count them")
    total = len(status)
    score = len(killed) / max(total - len(equivalent), 1)
    print(f"\n{module}: {total} mutants, {len(killed)} killed, {len(equivalent)} equivalent, "
          f"{len(survived)} survived; score {100 * score:.1f}% of the non-equivalent ({wall:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
