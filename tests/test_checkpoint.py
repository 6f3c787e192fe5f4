"""Checkpoint files without a training run: rotation keeps the previous file, a failed write leaves both files as
they were, a corrupt latest file falls back to the previous one, files of a newer format are refused, and an
architecture mismatch names the keys and tensors that differ."""

from __future__ import annotations

import pytest
import torch

from tdmpc2 import checkpoint as ckpt_io
from tdmpc2.agent import TDMPC2
from tdmpc2.config import parse_overrides
from tdmpc2.envs import EnvSpec

from .conftest import tiny_overrides

SPEC = EnvSpec(task="cartpole-balance", domain="dmcontrol", obs_shape=(5,), action_dim=1, episode_length=500)
RESUME = {"agent": {}, "trainer": {}, "rng": {}}  # the keys load_latest requires


def test_save_rotating_keeps_the_previous_file_and_survives_a_failed_write(tmp_path, monkeypatch):
    path = tmp_path / "models" / "checkpoint.pt"
    ckpt_io.save_rotating({"n": 1}, path)
    ckpt_io.save_rotating({"n": 2}, path)
    assert torch.load(ckpt_io.previous_path(path))["n"] == 1 and torch.load(path)["n"] == 2

    def full_disk(obj, f, *args, **kwargs):
        f.write(b"partial")
        raise OSError(28, "No space left on device")

    with monkeypatch.context() as m:
        m.setattr(torch, "save", full_disk)
        with pytest.raises(OSError, match="No space left"):
            ckpt_io.save_rotating({"n": 3}, path)
    assert torch.load(path)["n"] == 2 and torch.load(ckpt_io.previous_path(path))["n"] == 1
    assert not list(path.parent.glob(".*.tmp"))


def test_load_latest_falls_back_to_the_previous_file(tmp_path):
    path = tmp_path / "checkpoint.pt"
    ckpt_io.save_rotating({**RESUME, "format": ckpt_io.FORMAT, "version": ckpt_io.VERSION, "n": 1}, path)
    ckpt_io.save_rotating({**RESUME, "format": ckpt_io.FORMAT, "version": ckpt_io.VERSION, "n": 2}, path)
    ckpt, source, warnings = ckpt_io.load_latest(path)
    assert (ckpt["n"], source, warnings) == (2, path, [])
    path.write_bytes(path.read_bytes()[:100])  # truncated
    ckpt, source, warnings = ckpt_io.load_latest(path)
    assert ckpt["n"] == 1 and source == ckpt_io.previous_path(path)
    assert any("cannot read checkpoint" in w for w in warnings)
    assert any("resuming from the previous checkpoint" in w for w in warnings)
    ckpt_io.previous_path(path).unlink()
    with pytest.raises(ckpt_io.CheckpointError, match="no usable checkpoint"):
        ckpt_io.load_latest(path)


def test_a_newer_format_version_is_refused(tmp_path):
    path = tmp_path / "future.pt"
    ckpt_io.atomic_save({"format": ckpt_io.FORMAT, "version": ckpt_io.VERSION + 1}, path)
    with pytest.raises(ckpt_io.CheckpointError, match=f"format version {ckpt_io.VERSION + 1}.*upgrade"):
        ckpt_io.load_file(path)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        ckpt_io.load_file(tmp_path / "missing.pt")


def test_checkpoint_round_trip_and_architecture_mismatch(tmp_path):
    cfg = parse_overrides(tiny_overrides())
    agent = TDMPC2(cfg, SPEC)
    path = tmp_path / "agent.pt"
    ckpt_io.atomic_save(ckpt_io.make_checkpoint(agent, {"step": 7}), path)
    ckpt = ckpt_io.load_file(path)
    assert ckpt["trainer"] == {"step": 7} and ckpt["env_spec"]["obs_shape"] == (5,) and ckpt["buffer"] is None
    ckpt_io.check_compatible(ckpt, cfg, agent.model)  # the same configuration: no error
    other = TDMPC2(cfg, SPEC)
    other.load_state_dict(ckpt["agent"])
    for k, v in agent.model.state_dict().items():
        assert torch.equal(other.model.state_dict()[k], v), k
    wider = parse_overrides(tiny_overrides(mlp_dim=64))
    with pytest.raises(ckpt_io.CheckpointError, match=r"mlp_dim: checkpoint 32, current 64") as e:
        ckpt_io.check_compatible(ckpt, wider, TDMPC2(wider, SPEC).model)
    # Q layer 0: (num_q, mlp_dim, latent_dim + action_dim) = (2, 32, 16 + 1)
    assert "Qs.layers.0.weight: checkpoint (2, 32, 17), model (2, 64, 17)" in str(e.value)
    # agent.cfg: the configuration as saved (compile/dtype/fused_kernels resolved for the device)
    assert ckpt_io.changed_settings(ckpt["config"], agent.cfg.replace(steps=123)) == [f"steps: {cfg.steps!r} -> 123"]
