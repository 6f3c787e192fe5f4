"""Checkpoint-file behaviour that mutation testing showed untested (see docs/mutants.md): temporary-file names and
clean-up, the hard-link fallback, the helpers around resuming, and the exact messages of a refused checkpoint."""

from __future__ import annotations

import os
import random
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from torch import nn

from tdmpc2 import checkpoint as ckpt_io
from tdmpc2.agent import TDMPC2
from tdmpc2.config import parse_overrides
from tdmpc2.envs import EnvSpec

from .conftest import tiny_overrides

SPEC = EnvSpec(task="cartpole-balance", domain="dmcontrol", obs_shape=(5,), action_dim=1, episode_length=500)
RESUME = {"format": ckpt_io.FORMAT, "version": ckpt_io.VERSION, "agent": {}, "trainer": {}, "rng": {}}


def test_temporary_files_are_hidden_next_to_the_target_and_removed_when_renaming_fails(tmp_path, monkeypatch):
    path = tmp_path / "deep" / "er" / "final.pt"
    seen = []
    real_replace = os.replace

    def recording(src, dst):
        seen.append((Path(src), Path(dst)))
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", recording)
    ckpt_io.atomic_save({"n": 1}, path)
    ((tmp, dst),) = seen
    assert dst == path and tmp.parent == path.parent and tmp.name.startswith(".final.pt.") and tmp.name.endswith(".tmp")
    assert torch.load(path)["n"] == 1 and not tmp.exists()

    def failing_replace(src, dst):
        raise OSError(18, "Invalid cross-device link")

    monkeypatch.setattr(os, "replace", failing_replace)
    with pytest.raises(OSError, match="cross-device"):
        ckpt_io.atomic_save({"n": 2}, path)
    assert sorted(p.name for p in path.parent.iterdir()) == ["final.pt"]
    assert torch.load(path)["n"] == 1


def test_rotation_copies_where_hard_links_are_unsupported(tmp_path, monkeypatch):
    path = tmp_path / "checkpoint.pt"
    ckpt_io.save_rotating({"n": 1}, path)

    def no_links(src, dst):
        raise OSError(1, "Operation not permitted")

    monkeypatch.setattr(os, "link", no_links)
    ckpt_io.save_rotating({"n": 2}, path)
    ckpt_io.save_rotating({"n": 3}, path)
    assert torch.load(path)["n"] == 3 and torch.load(tmp_path / "checkpoint.prev.pt")["n"] == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.prev.pt", "checkpoint.pt"]


def test_a_failing_copy_to_the_previous_name_leaves_both_files(tmp_path, monkeypatch):
    path = tmp_path / "checkpoint.pt"
    ckpt_io.save_rotating({"n": 1}, path)
    ckpt_io.save_rotating({"n": 2}, path)

    def failing_replace(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", failing_replace)
    with pytest.raises(OSError, match="No space left"):
        ckpt_io.save_rotating({"n": 3}, path)
    monkeypatch.undo()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.prev.pt", "checkpoint.pt"]
    assert torch.load(path)["n"] == 2 and torch.load(tmp_path / "checkpoint.prev.pt")["n"] == 1


def test_checkpoint_exists_with_either_file(tmp_path):
    path = tmp_path / "checkpoint.pt"
    assert not ckpt_io.checkpoint_exists(path)
    ckpt_io.previous_path(path).write_bytes(b"x")
    assert ckpt_io.checkpoint_exists(path)
    ckpt_io.previous_path(path).unlink()
    path.write_bytes(b"x")
    assert ckpt_io.checkpoint_exists(path)


def test_load_latest_names_missing_keys_and_the_missing_file(tmp_path):
    path = tmp_path / "checkpoint.pt"
    with pytest.raises(ckpt_io.CheckpointError) as e:
        ckpt_io.load_latest(path)
    assert str(e.value) == f"no usable checkpoint to resume from: {path} does not exist"
    ckpt_io.atomic_save({"format": ckpt_io.FORMAT, "version": 1, "agent": {}}, path)
    with pytest.raises(ckpt_io.CheckpointError) as e:
        ckpt_io.load_latest(path)
    assert str(e.value) == f"no usable checkpoint to resume from: checkpoint {str(path)!r} lacks trainer, rng"
    ckpt, source, warnings = ckpt_io.load_latest(path, required=("agent",))
    assert source == path and warnings == [] and ckpt["agent"] == {}
    ckpt_io.atomic_save(RESUME, ckpt_io.previous_path(path))
    ckpt, source, warnings = ckpt_io.load_latest(path)
    assert source == ckpt_io.previous_path(path)
    assert warnings == [f"warning: checkpoint {str(path)!r} lacks trainer, rng",
                        f"warning: resuming from the previous checkpoint {ckpt_io.previous_path(path)} instead"]


def test_changed_settings_skips_architecture_ignored_and_unknown_keys():
    cfg = parse_overrides(tiny_overrides())
    saved = cfg.to_dict()
    saved.update(mlp_dim=999, resume=not cfg.resume, no_such_key=1, seed=cfg.seed + 1, eval_freq=cfg.eval_freq)
    assert ckpt_io.changed_settings(saved, cfg) == [f"seed: {cfg.seed + 1!r} -> {cfg.seed!r}"]
    assert ckpt_io.changed_settings(saved, cfg, ignore=("seed",)) == [f"resume: {saved['resume']!r} -> "
                                                                     f"{cfg.resume!r}"]
    # tuples come back from a checkpoint as lists: the same value, not a change
    current = SimpleNamespace(tasks=("a", "b"))
    assert ckpt_io.changed_settings({"tasks": ["a", "b"]}, current) == []
    assert ckpt_io.changed_settings({"tasks": ["a", "c"]}, current) == ["tasks: ['a', 'c'] -> ('a', 'b')"]


def test_atomic_write_text(tmp_path):
    path = tmp_path / "logs" / "eval.csv"
    ckpt_io.atomic_write_text("a,b\n1,2\n", path)
    ckpt_io.atomic_write_text("a,b\n3,4\n", path)
    assert path.read_text() == "a,b\n3,4\n" and [p.name for p in path.parent.iterdir()] == ["eval.csv"]


def test_rng_state_round_trip_restores_python_numpy_and_torch():
    ckpt_io.set_rng_state(ckpt_io.rng_state())  # a no-op round trip first (keys as expected)
    state = ckpt_io.rng_state()
    first = (random.random(), np.random.rand(), torch.rand(1).item())
    ckpt_io.set_rng_state(state)
    assert (random.random(), np.random.rand(), torch.rand(1).item()) == first


def test_make_checkpoint_and_load_file_of_an_official_checkpoint(tmp_path):
    agent = TDMPC2(parse_overrides(tiny_overrides()), SPEC)
    ckpt = ckpt_io.make_checkpoint(agent, {"step": 3})
    assert (ckpt["format"], ckpt["version"], ckpt["trainer"], ckpt["buffer"]) == ("tdmpc2", 1, {"step": 3}, None)
    assert ckpt["config"] == agent.cfg.to_dict() and ckpt["env_spec"]["task"] == "cartpole-balance"
    assert set(ckpt["rng"]) >= {"python", "numpy", "torch"} and set(ckpt["agent"]) >= {"model", "scale"}
    path = tmp_path / "official.pt"
    torch.save({"model": {"_encoder.state.0.weight": torch.ones(2), "_Qs.params.0": torch.zeros(2)}}, path)
    loaded = ckpt_io.load_file(path)
    assert set(loaded) == {"format", "version", "agent", "official"}
    assert (loaded["format"], loaded["version"], loaded["official"]) == ("tdmpc2", 1, True)
    assert set(loaded["agent"]["model"]) == {"encoder.0.weight", "Qs.layers.0.weight", "target_Qs.layers.0.weight"}
    torch.save({"format": "tdmpc2", "n": 5}, path)  # no version: read as version 0
    assert ckpt_io.load_file(path)["n"] == 5
    path.write_bytes(b"not a checkpoint")
    with pytest.raises(ckpt_io.CheckpointError, match=f"^cannot read checkpoint {str(path)!r}: "):
        ckpt_io.load_file(path)


class Named(nn.Module):
    """A module whose state dict holds exactly the given (name, shape) buffers."""

    def __init__(self, shapes: dict[str, tuple[int, ...]]) -> None:
        super().__init__()
        for name, shape in shapes.items():
            self.register_buffer(name, torch.zeros(shape))


def refusal(ckpt, cfg, model) -> list[str]:
    with pytest.raises(ckpt_io.CheckpointError) as e:
        ckpt_io.check_compatible(ckpt, cfg, model)
    text = str(e.value)
    head = "checkpoint does not match the current configuration:\n  - "
    tail = "\nPass the task/model_size (and obs, episodic) the checkpoint was trained with."
    assert text.startswith(head) and text.endswith(tail)
    return text[len(head):-len(tail)].split("\n  - ")


def test_check_compatible_lists_missing_unexpected_and_reshaped_tensors_capped():
    cfg = parse_overrides(tiny_overrides())
    own = {f"m{i:02d}": (1,) for i in range(10)} | {f"s{i:02d}": (2,) for i in range(12)} | {"both": (1,)}
    state = {f"u{i}": torch.zeros(1) for i in range(3)} | {f"s{i:02d}": torch.zeros(3) for i in range(12)}
    state["both"] = torch.zeros(1)
    problems = refusal({"agent": {"model": state}}, cfg, Named(own))
    missing = ", ".join(f"m{i:02d}" for i in range(8))
    assert problems == [f"missing in checkpoint: {missing} ...", "not in model: u0, u1, u2",
                        *[f"s{i:02d}: checkpoint (3,), model (2,)" for i in range(10)]]
    # nothing differs: no error (config keys absent from the checkpoint are not compared)
    ckpt_io.check_compatible({"config": {}, "agent": {"model": {"both": torch.zeros(1)}}}, cfg,
                             Named({"both": (1,)}))


def test_check_compatible_names_the_task_difference():
    model = Named({"w": (1,)})
    state = {"agent": {"model": {"w": torch.zeros(1)}}}
    cfg = parse_overrides(tiny_overrides(task="cartpole-balance"))
    problems = refusal({"config": {"task": "walker-run", "mlp_dim": cfg.mlp_dim}, **state}, cfg, model)
    assert problems == ["task: checkpoint 'walker-run', current 'cartpole-balance'"]
    two = parse_overrides(tiny_overrides(task="set:cartpole-balance,walker-run"))
    # the same tasks written another way is the same set: accepted
    ckpt_io.check_compatible({"config": {"task": "set:cartpole-balance, walker-run"}, **state}, two, model)
    problems = refusal({"config": {"task": "set:walker-run,cartpole-balance"}, **state}, two, model)
    assert problems == ["task: another task set: the checkpoint has 2 tasks, the current set 2; the same tasks in "
                        "another order (task ids are positions): id 0 is walker-run in the checkpoint, "
                        "cartpole-balance in the current set"]
    problems = refusal({"config": {"task": "set:no-such-task-xyz"}, **state}, two, model)
    assert len(problems) == 1
    assert problems[0].startswith("task: checkpoint set:no-such-task-xyz, current set:cartpole-balance,walker-run (")


def interrupt_after(real):
    """A wrapper of ``real`` that completes the call, then raises KeyboardInterrupt (a Ctrl-C right after it)."""

    def wrapper(*args, **kwargs):
        real(*args, **kwargs)
        raise KeyboardInterrupt

    return wrapper


def test_an_interrupt_right_after_a_rename_is_reraised_as_it_is(tmp_path, monkeypatch):
    """The clean-up of the (already renamed) temporary file finds nothing to remove and lets the interrupt through."""
    path = tmp_path / "checkpoint.pt"
    monkeypatch.setattr(os, "replace", interrupt_after(os.replace))
    with pytest.raises(KeyboardInterrupt):
        ckpt_io.atomic_save({"n": 1}, path)
    with pytest.raises(KeyboardInterrupt):
        ckpt_io.save_rotating({"n": 2}, path)  # interrupted after moving the old file to the previous name
    monkeypatch.undo()
    monkeypatch.setattr(ckpt_io, "_fsync_dir", interrupt_after(ckpt_io._fsync_dir))
    with pytest.raises(KeyboardInterrupt):
        ckpt_io.save_rotating({"n": 3}, path)  # interrupted after the new file was renamed into place
    assert torch.load(path)["n"] == 3 and torch.load(ckpt_io.previous_path(path))["n"] == 1


def test_a_temporary_file_removed_during_the_write_does_not_mask_the_error(tmp_path, monkeypatch):
    def vanishing_save(obj, f, *args, **kwargs):
        for p in tmp_path.glob(".*.tmp"):
            p.unlink()
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(torch, "save", vanishing_save)
    with pytest.raises(OSError, match="Input/output error"):
        ckpt_io.atomic_save({"n": 1}, tmp_path / "final.pt")


def test_the_folder_sync_is_best_effort(tmp_path, monkeypatch):
    """Where a folder cannot be opened (Windows) the rotation still completes."""
    real_open = os.open

    def no_dir_open(file, *args, **kwargs):
        if Path(file).is_dir():
            raise PermissionError(13, "Permission denied")
        return real_open(file, *args, **kwargs)

    monkeypatch.setattr(os, "open", no_dir_open)
    ckpt_io.save_rotating({"n": 1}, tmp_path / "checkpoint.pt")
    monkeypatch.undo()
    assert torch.load(tmp_path / "checkpoint.pt")["n"] == 1


def test_the_previous_file_is_linked_through_a_hidden_temporary_name(tmp_path, monkeypatch):
    path = tmp_path / "checkpoint.pt"
    ckpt_io.save_rotating({"n": 1}, path)
    links = []
    real_link = os.link

    def recording(src, dst):
        links.append((Path(src), Path(dst)))
        return real_link(src, dst)

    monkeypatch.setattr(os, "link", recording)
    ckpt_io.save_rotating({"n": 2}, path)
    ((src, tmp),) = links
    assert src == path and tmp.parent == tmp_path
    assert tmp.name.startswith(".checkpoint.prev.pt.") and tmp.name.endswith(".tmp") and not tmp.exists()


def test_atomic_write_text_uses_a_hidden_temporary_next_to_the_file(tmp_path, monkeypatch):
    path = tmp_path / "a" / "b" / "train.csv"  # two missing folders
    seen = []
    real_replace = os.replace

    def recording(src, dst):
        seen.append(Path(src))
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", recording)
    ckpt_io.atomic_write_text("x\n", path)
    ((tmp,),) = [seen]
    assert tmp.parent == path.parent and tmp.name.startswith(".train.csv.") and tmp.name.endswith(".tmp")
    assert path.read_text() == "x\n"


def test_load_latest_uses_the_previous_file_when_the_latest_is_gone(tmp_path):
    path = tmp_path / "checkpoint.pt"
    ckpt_io.atomic_save(RESUME, ckpt_io.previous_path(path))
    _, source, warnings = ckpt_io.load_latest(path)
    assert source == ckpt_io.previous_path(path)
    assert warnings == [f"warning: resuming from the previous checkpoint {source} instead"]


def test_load_latest_joins_the_errors_of_both_files(tmp_path):
    path = tmp_path / "checkpoint.pt"
    path.write_bytes(b"garbage")
    ckpt_io.atomic_save({"format": ckpt_io.FORMAT, "version": 1}, ckpt_io.previous_path(path))
    with pytest.raises(ckpt_io.CheckpointError) as e:
        ckpt_io.load_latest(path, required=("agent",))
    first, second = str(e.value).removeprefix("no usable checkpoint to resume from: ").split("; ")
    assert first.startswith(f"cannot read checkpoint {str(path)!r}: ")
    assert second == f"checkpoint {str(ckpt_io.previous_path(path))!r} lacks agent"


class FakeCuda:
    """torch.cuda as seen on a machine with a GPU, for the RNG-state bookkeeping only."""

    def __init__(self) -> None:
        self.restored = None

    def is_available(self) -> bool:
        return True

    def get_rng_state_all(self):
        return ["gpu0-state"]

    def set_rng_state_all(self, states) -> None:
        self.restored = states


def test_rng_state_includes_and_restores_the_cuda_generators(monkeypatch):
    fake = FakeCuda()
    monkeypatch.setattr(torch, "cuda", fake)
    state = ckpt_io.rng_state()
    assert state["cuda"] == ["gpu0-state"]
    ckpt_io.set_rng_state({k: v for k, v in state.items() if k != "cuda"})
    assert fake.restored is None  # a checkpoint written without a GPU restores no CUDA state
    ckpt_io.set_rng_state(state | {"cuda": ["saved"]})
    assert fake.restored == ["saved"]


def test_make_checkpoint_holds_the_buffer_state():
    from tdmpc2.buffer import ReplayBuffer

    from .test_buffer import episode

    agent = TDMPC2(parse_overrides(tiny_overrides()), SPEC)
    buf = ReplayBuffer(50, horizon=3, batch_size=2)
    buf.add(episode(5, 0))
    ckpt = ckpt_io.make_checkpoint(agent, {}, buf)
    assert ckpt["buffer"]["num_episodes"] == 1 and torch.equal(ckpt["buffer"]["data"]["obs"], episode(5, 0)["obs"])


def test_load_file_of_a_missing_file_names_it(tmp_path):
    with pytest.raises(FileNotFoundError) as e:
        ckpt_io.load_file(tmp_path / "nope.pt")
    assert str(e.value) == f"checkpoint {str(tmp_path / 'nope.pt')!r} does not exist"


def test_a_single_task_checkpoint_against_a_task_set():
    model = Named({"w": (1,)})
    state = {"agent": {"model": {"w": torch.zeros(1)}}}
    two = parse_overrides(tiny_overrides(task="set:cartpole-balance,walker-run"))
    problems = refusal({"config": {"task": "walker-run"}, **state}, two, model)
    assert problems == ["task: checkpoint 'walker-run', current 'set:cartpole-balance,walker-run'"]


@pytest.mark.parametrize(("n_missing", "n_unexpected"), [(8, 9), (9, 8)])
def test_name_lists_are_cut_after_eight_names(n_missing, n_unexpected):
    cfg = parse_overrides(tiny_overrides())
    own = {f"m{i}": (1,) for i in range(n_missing)}
    state = {f"u{i}": torch.zeros(1) for i in range(n_unexpected)}
    missing, unexpected = refusal({"agent": {"model": state}}, cfg, Named(own))

    def listed(prefix, n):
        return ", ".join(f"{prefix}{i}" for i in range(min(n, 8))) + (" ..." if n > 8 else "")

    assert missing == f"missing in checkpoint: {listed('m', n_missing)}"
    assert unexpected == f"not in model: {listed('u', n_unexpected)}"
