"""Shared fixtures: small configs on the CPU, seeded."""

from __future__ import annotations

import os

import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")
# Tests use tiny networks, where a second intra-op thread only adds synchronisation overhead.
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield


def tiny_overrides(**extra) -> list[str]:
    """A small, fast architecture for behaviour tests (not the paper's sizes)."""
    base = dict(model_size=1, mlp_dim=32, enc_dim=32, latent_dim=16, num_samples=32, num_elites=4,
                num_pi_trajs=2, iterations=1, batch_size=8, device="cpu", progress="false",
                # the float32 eager path unless a test asks for a fast path (compiling costs minutes)
                compile="false", dtype="float32")
    base.update(extra)
    return [f"{k}={v}" for k, v in base.items()]
