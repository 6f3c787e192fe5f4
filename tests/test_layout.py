"""Module layout: the online trainer (tdmpc2.trainer) and the offline one (tdmpc2.offline) sit side by side on the
shared modules (tdmpc2.evaluation, tdmpc2.runs); neither imports the other, and the dispatcher lives in tdmpc2.train."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

import tdmpc2

SRC = Path(tdmpc2.__file__).parent


def _imported_modules(module: str) -> set[str]:
    """Absolute names of every module that ``tdmpc2.<module>`` imports, at the top or inside a function."""
    tree = ast.parse((SRC / f"{module}.py").read_text())
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0:
                base = node.module or ""
            else:  # relative to the package tdmpc2 (these modules are top-level in it)
                base = "tdmpc2" + (f".{node.module}" if node.module else "")
            names.add(base)
            names.update(f"{base}.{a.name}" for a in node.names)  # `from . import offline`
    return names


@pytest.mark.parametrize("module, other", [("trainer", "offline"), ("offline", "trainer")])
def test_trainers_do_not_import_each_other(module, other):
    imported = _imported_modules(module)
    assert f"tdmpc2.{other}" not in imported
    if module == "offline":  # nor through the dispatcher, which imports both trainers
        assert "tdmpc2.train" not in imported
    assert {"tdmpc2.evaluation", "tdmpc2.runs"} <= imported


@pytest.mark.parametrize("module, other", [("trainer", "offline"), ("offline", "trainer")])
def test_importing_one_trainer_leaves_the_other_unloaded(module, other):
    code = f"import sys, tdmpc2.{module}; print('tdmpc2.{other}' in sys.modules, 'tdmpc2.train' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "False"]


def test_trainer_keeps_its_public_names():
    from tdmpc2 import evaluation, runs
    from tdmpc2.train import train as dispatch
    from tdmpc2.trainer import NonFiniteError, OnlineTrainer, TrainResult, evaluate, evaluate_tasks, train

    assert train is dispatch
    assert evaluate is evaluation.evaluate and evaluate_tasks is evaluation.evaluate_tasks
    assert TrainResult is runs.TrainResult and NonFiniteError is runs.NonFiniteError
    assert OnlineTrainer.__module__ == "tdmpc2.trainer"
    import tdmpc2.trainer as trainer_module

    with pytest.raises(AttributeError):
        _ = trainer_module.no_such_name
