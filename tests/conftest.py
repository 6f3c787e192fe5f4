"""Shared fixtures: small configs on the CPU, seeded."""

from __future__ import annotations

import os

import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")
torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield


def tiny_overrides(**extra) -> list[str]:
    """A small, fast architecture for behaviour tests (not the paper's sizes)."""
    base = dict(model_size=1, mlp_dim=64, enc_dim=64, latent_dim=32, num_samples=64, num_elites=8,
                num_pi_trajs=4, iterations=2, batch_size=16, device="cpu", progress="false")
    base.update(extra)
    return [f"{k}={v}" for k, v in base.items()]
