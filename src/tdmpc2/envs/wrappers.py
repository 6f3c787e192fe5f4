"""Generic Gymnasium wrappers, one job each. ``terminated`` and ``truncated`` are kept apart throughout."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np


class ActionRepeat(gym.Wrapper):
    """Repeat each action ``repeat`` times and sum the rewards. Stops early when the episode terminates or is
    truncated by the underlying env; ``info`` is that of the last inner step, so ``success`` is the flag at the
    final simulator step (spec §8.13)."""

    def __init__(self, env: gym.Env, repeat: int) -> None:
        if not isinstance(repeat, int) or repeat < 1:
            raise ValueError(f"action repeat must be a positive integer, got {repeat!r}")
        super().__init__(env)
        self.repeat = repeat

    def step(self, action: Any):
        total = 0.0
        for _ in range(self.repeat):
            obs, reward, terminated, truncated, info = self.env.step(action)
            total += float(reward)
            if terminated or truncated:
                break
        return obs, total, terminated, truncated, info


class SuccessInfo(gym.Wrapper):
    """Guarantee ``info["success"]`` (float, 0.0 where the task has no success notion) on every step."""

    def __init__(self, env: gym.Env, key: str = "success") -> None:
        super().__init__(env)
        self.key = key

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        info["success"] = float(info.get(self.key, 0.0))
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["success"] = float(info.get(self.key, 0.0))
        return obs, reward, terminated, truncated, info


class NormalizeActions(gym.ActionWrapper):
    """Expose a [-1, 1]^A Box and rescale linearly to the wrapped env's bounds (the agent always acts in [-1, 1])."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        space = env.action_space
        if not isinstance(space, gym.spaces.Box):
            raise TypeError(f"TD-MPC2 needs a continuous (Box) action space, got {space}")
        self._low = np.asarray(space.low, dtype=np.float64)
        self._high = np.asarray(space.high, dtype=np.float64)
        if not (np.all(np.isfinite(self._low)) and np.all(np.isfinite(self._high))):
            raise ValueError("the action space must have finite bounds to be rescaled to [-1, 1]")
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=space.shape, dtype=np.float32)

    def action(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        out = self._low + (a + 1.0) * 0.5 * (self._high - self._low)
        return out.astype(self.env.action_space.dtype)


class Float32Obs(gym.ObservationWrapper):
    """Cast float observations to float32 (pixel observations stay uint8)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        space = env.observation_space
        if isinstance(space, gym.spaces.Box) and space.dtype != np.uint8:
            self.observation_space = gym.spaces.Box(
                space.low.astype(np.float32), space.high.astype(np.float32), dtype=np.float32
            )

    def observation(self, obs):
        obs = np.asarray(obs)
        return obs if obs.dtype == np.uint8 else obs.astype(np.float32)
