"""Evaluation of an agent without exploration noise, shared by the online and offline trainers and ``tdmpc2
evaluate``: single-task episodes (:func:`evaluate`) and per-task evaluation of a multitask agent
(:func:`evaluate_tasks`, tasks with the same episode length side by side) with the reference's normalized score
(:func:`normalized_score`)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import gymnasium as gym
import numpy as np
import torch

from . import tasks as T
from .agent import TDMPC2
from .runs import to_tensor
from .stop import StopRequest

if TYPE_CHECKING:
    from .envs.multitask import MultitaskEnv


def evaluate(
    agent: TDMPC2, env: gym.Env, episodes: int, seed: int | None = None, video: list | None = None,
    task: int | None = None,
    stop: StopRequest | None = None, on_episode=None, abandon: bool = False, finished: Sequence[dict] = (),
) -> dict:
    """Run ``episodes`` evaluation episodes without exploration noise; returns mean reward/success/length,
    ``episode_reward_min`` / ``episode_reward_max`` (the spread over the episodes: whether a low mean is one fallen
    episode or all of them) and ``episodes``, the number run. If ``video`` is a list, the frames of the first
    episode are appended to it.
    ``task``: the task id within a multitask set (the env is reset to that task and the agent is conditioned on
    it). ``stop``: once set, no further episode starts (the result then has fewer than ``episodes``); with
    ``abandon``, the episode in progress is dropped at its next agent step as well (training runs, which keep the
    finished episodes and run that one again on resume: an evaluation episode is 500-1000 planning calls, minutes
    on a slow CPU and longer than a scheduler's grace period after SIGTERM).
    ``on_episode(i, result)``: called after episode ``i`` (0-based) with its reward, success and length, for
    progress output and for recording an evaluation in progress.
    ``finished``: the results (as ``on_episode`` received them) of the first episodes of this evaluation, run
    before a stop cut it short; the evaluation continues with episode ``len(finished)`` (its seed ``seed +
    len(finished)``) and the summary covers them all. With the global RNG states as they were after the last of them,
    the continued evaluation equals an uninterrupted one."""
    finished = list(finished)[:episodes]
    rewards = [float(d["episode_reward"]) for d in finished]
    successes = [float(d["episode_success"]) for d in finished]
    lengths = [float(d["episode_length"]) for d in finished]
    options = {"task": task} if task is not None else None
    task_t = torch.tensor([task]) if task is not None else None
    for i in range(len(finished), episodes):
        if stop:
            break
        obs, info = env.reset(seed=None if seed is None else seed + i, options=options)
        done, ep_reward, t = False, 0.0, 0
        while not done:
            if abandon and stop:
                break
            if video is not None and i == 0:  # (a continued evaluation whose first episode ran before has none)
                video.append(env.unwrapped.render())
            action = agent.act(to_tensor(obs).unsqueeze(0), t0=t == 0, eval_mode=True, task=task_t)[0]
            obs, reward, terminated, truncated, info = env.step(action.numpy())
            ep_reward += float(reward)
            t += 1
            done = terminated or truncated
        if not done:
            break  # stopped mid-episode: a partial return is no evaluation result
        rewards.append(ep_reward)
        successes.append(float(info.get("success", 0.0)))
        lengths.append(t)
        if on_episode is not None:
            on_episode(i, {"episode_reward": ep_reward, "episode_success": successes[-1], "episode_length": t})
    return _summary(rewards, successes, lengths)


def _summary(rewards: Sequence[float], successes: Sequence[float], lengths: Sequence[float]) -> dict:
    """An evaluation's result from its episodes' returns, final successes and lengths (NaN where none ran)."""
    def over(f, v):
        return float(f(v)) if v else float("nan")

    return {
        "episode_reward": over(np.mean, rewards),
        "episode_reward_min": over(np.min, rewards),
        "episode_reward_max": over(np.max, rewards),
        "episode_success": over(np.mean, successes),
        "episode_length": over(np.mean, lengths),
        "episodes": len(rewards),
    }


def has_normalized_score(task: str) -> bool:
    """Whether the paper's normalized score is defined for a task: Meta-World (success) and DMControl (returns in
    [0, 1000]) tasks. Returns of other domains in a set of your own (gym/<id>, MyoSuite, ...) have no common scale."""
    return task.startswith(("mw-", "dmc/")) or task in T.DMC_TASKS


def normalized_score(task: str, result: dict) -> float:
    """The reference's per-task score of a multitask evaluation: success x 100 for Meta-World, reward / 10 for
    DMControl (returns in [0, 1000]); NaN where it is not defined (:func:`has_normalized_score`). The set's
    normalized score is the mean over its tasks that have one."""
    if task.startswith("mw-"):
        return 100.0 * result["episode_success"]
    return result["episode_reward"] / 10.0 if has_normalized_score(task) else float("nan")


def evaluate_tasks(
    agent: TDMPC2, env: MultitaskEnv, episodes: int, tasks: list[int] | None = None, seed: int | None = None,
    on_task=None, batched: bool = True, stop: StopRequest | None = None, video: list | None = None,
    abandon: bool = False, finished: dict[str, Sequence[dict]] | None = None, on_episodes=None,
) -> dict:
    """Evaluate a multitask agent on the tasks ``tasks`` (ids; default all) of its set, ``episodes`` each.

    ``batched`` (default): the tasks with the same episode length run side by side, one batched planning call
    per step for all of them (an mt80 evaluation is then 2 x 500 + ... planning calls per episode round instead of
    30 x 500 + 50 x 100), episode ``e`` of every task reset with seed ``seed + e`` as in :func:`evaluate`. With
    ``batched=False`` the tasks are evaluated one after another by :func:`evaluate`.

    Returns ``{"tasks": {name: result}, "normalized_score": mean score, "scored_tasks": the tasks it is the mean
    over (those with a defined score; NaN when none), "mean": the mean over tasks of reward and success, "stopped":
    bool}``; ``on_task(name, result)`` is called as tasks finish (for progress output). ``stop``: once set, no
    further episode (round) starts; ``stopped`` says whether the evaluation was cut short (its results then cover
    fewer episodes or tasks).
    ``video``: if a list, the frames of the first episode of the first task of ``tasks`` are appended to it.
    ``abandon``: a stop also drops the episodes in progress at their next agent step (else they finish).
    ``finished``: per task name, the results of its first episodes, run before a stop cut the evaluation short
    (as ``on_episodes`` received them); the evaluation continues after them, as :func:`evaluate` does.
    ``on_episodes(results)``: called whenever episodes have finished, with ``{name: [episode result, ...]}`` of all
    finished so far (``finished`` included), for recording an evaluation in progress; the global RNG states are then
    those a continued evaluation must start from.
    """
    ids = list(range(len(env.tasks))) if tasks is None else list(tasks)
    so_far: dict[str, list[dict]] = {env.tasks[i]: list((finished or {}).get(env.tasks[i], ()))[:episodes] for i in ids}
    results: dict[str, dict] = {}

    def record(name: str, result: dict) -> None:
        so_far[name].append(result)
        if on_episodes is not None:
            on_episodes({n: list(v) for n, v in so_far.items()})

    if not batched:
        for i in ids:
            if stop:
                break
            name = env.tasks[i]
            results[name] = evaluate(agent, env, episodes, seed=seed, task=i, stop=stop, abandon=abandon,
                                     finished=so_far[name], on_episode=lambda _i, r, name=name: record(name, r),
                                     video=video if i == ids[0] else None)
            if on_task is not None:
                on_task(env.tasks[i], results[env.tasks[i]])
    else:
        groups: dict[int, list[int]] = {}
        for i in ids:
            groups.setdefault(env.spec_of(i).episode_length, []).append(i)
        for group in groups.values():
            if stop:
                break
            per_task = _evaluate_side_by_side(agent, env, group, episodes, seed, stop, abandon=abandon,
                                              finished={i: so_far[env.tasks[i]] for i in group}, record=record,
                                              video=video if ids[0] in group else None)
            for i in group:
                results[env.tasks[i]] = per_task[i]
                if on_task is not None:
                    on_task(env.tasks[i], per_task[i])
        results = {env.tasks[i]: results[env.tasks[i]] for i in ids if env.tasks[i] in results}  # in the order asked
    stopped = len(results) < len(ids) or any(r["episodes"] < episodes for r in results.values())
    scored = [n for n in results if has_normalized_score(n)]
    score = float(np.mean([normalized_score(n, results[n]) for n in scored])) if scored else float("nan")
    mean = {k: float(np.mean([r[k] for r in results.values()])) if results else float("nan")
            for k in ("episode_reward", "episode_success")}
    return {"tasks": results, "normalized_score": score, "scored_tasks": scored, "mean": mean, "stopped": stopped}


def _evaluate_side_by_side(agent: TDMPC2, env: MultitaskEnv, ids: list[int], episodes: int, seed: int | None,
                           stop: StopRequest | None = None, video: list | None = None, abandon: bool = False,
                           finished: dict[int, Sequence[dict]] | None = None, record=None) -> dict[int, dict]:
    """``episodes`` evaluation episodes of each task of ``ids`` (a MultitaskEnv's), all tasks stepped together with
    one planning call for the N = len(ids) states per step. Finished episodes keep their slot (their actions are
    ignored) so the batch shape, and with it any compiled graph, stays the same. ``video``: a list that receives
    the frames of the first episode of ``ids[0]``. ``finished``: per task id, its episodes run before (the
    rounds continue after the fewest of them); ``record(name, result)``: called for each episode of a finished
    round; ``abandon``: a stop drops the round in progress at its next agent step."""
    n = len(ids)
    subs = [env.env(i) for i in ids]
    task = torch.tensor(ids)
    before = finished or {}
    start = min((len(before.get(i, ())) for i in ids), default=0)
    stats: dict[int, dict[str, list[float]]] = {
        i: {k: [float(d[key]) for d in list(before.get(i, ()))[:start]]
            for k, key in (("r", "episode_reward"), ("s", "episode_success"), ("l", "episode_length"))}
        for i in ids
    }
    for e in range(start, episodes):
        if stop:
            break
        obs = [env.pad(sub.reset(seed=None if seed is None else seed + e)[0]) for sub in subs]
        done = [False] * n
        ret, length, success = [0.0] * n, [0] * n, [0.0] * n
        t = 0
        while not all(done):
            if abandon and stop:
                break
            if video is not None and e == 0 and not done[0]:
                video.append(subs[0].unwrapped.render())
            batch = torch.from_numpy(np.stack(obs)).float()
            actions = agent.act(batch, t0=t == 0, eval_mode=True, task=task)
            for j, (i, sub) in enumerate(zip(ids, subs, strict=True)):
                if done[j]:
                    continue
                o, r, terminated, truncated, info = sub.step(actions[j, : env.action_dims[i]].numpy())
                obs[j] = env.pad(o)
                ret[j] += float(r)
                length[j] += 1
                success[j] = float(info.get("success", 0.0))
                done[j] = bool(terminated or truncated)
            t += 1
        if not all(done):
            break  # stopped mid-round: partial returns are no evaluation result
        for j, i in enumerate(ids):
            stats[i]["r"].append(ret[j])
            stats[i]["s"].append(success[j])
            stats[i]["l"].append(length[j])
        if record is not None:
            for j, i in enumerate(ids):
                record(env.tasks[i], {"episode_reward": ret[j], "episode_success": success[j],
                                      "episode_length": length[j]})
    return {i: _summary(v["r"], v["s"], v["l"]) for i, v in stats.items()}


__all__ = ["evaluate", "evaluate_tasks", "has_normalized_score", "normalized_score"]
