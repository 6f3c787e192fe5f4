"""TD-MPC2 (Hansen, Su, Wang, ICLR 2024) in PyTorch: model-based RL with an implicit world model, MPPI
planning in latent space guided by a policy prior, on CPU and GPU."""

import os

# MuJoCo picks its OpenGL backend at first import; glfw (its default) fails without a display.
os.environ.setdefault("MUJOCO_GL", "egl")

from .agent import TDMPC2, Batch
from .config import MODEL_SIZES, Config, ConfigError, parse_overrides
from .envs import EnvSpec, make_env, register
from .planner import MPPI
from .world_model import WorldModel

__version__ = "0.1.0"
__all__ = [
    "MODEL_SIZES", "MPPI", "TDMPC2", "Batch", "Config", "ConfigError", "EnvSpec", "WorldModel", "make_env",
    "parse_overrides", "register",
]
