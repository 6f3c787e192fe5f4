"""Task names and task-set facts (paper Appendix "Task domains"; spec §5).

Everything here is static so that task names can be checked, suggested and described (``tdmpc2 describe
task=mt80``) before any simulator or dataset is installed.
"""

from __future__ import annotations

# 28 original DMControl tasks of the paper (39 DMControl tasks = these + 11 custom ones).
DMC_ORIGINAL: tuple[str, ...] = (
    "acrobot-swingup", "cartpole-balance", "cartpole-balance-sparse", "cartpole-swingup",
    "cartpole-swingup-sparse", "cheetah-run", "cup-catch", "dog-run", "dog-trot", "dog-stand", "dog-walk",
    "finger-spin", "finger-turn-easy", "finger-turn-hard", "fish-swim", "hopper-hop", "hopper-stand",
    "humanoid-run", "humanoid-stand", "humanoid-walk", "pendulum-swingup", "quadruped-run", "quadruped-walk",
    "reacher-easy", "reacher-hard", "walker-run", "walker-stand", "walker-walk",
)
DMC_CUSTOM: tuple[str, ...] = (
    "cheetah-jump", "cheetah-run-back", "cheetah-run-backwards", "cheetah-run-front", "cup-spin",
    "hopper-hop-backwards", "pendulum-spin", "reacher-three-easy", "reacher-three-hard", "walker-run-backwards",
    "walker-walk-backwards",
)
DMC_TASKS: tuple[str, ...] = DMC_ORIGINAL + DMC_CUSTOM

METAWORLD_TASKS: tuple[str, ...] = tuple(
    "mw-" + n
    for n in (
        "assembly", "basketball", "button-press-topdown", "button-press-topdown-wall", "button-press",
        "button-press-wall", "coffee-button", "coffee-pull", "coffee-push", "dial-turn", "disassemble",
        "door-open", "door-close", "drawer-close", "drawer-open", "faucet-open", "faucet-close", "hammer",
        "handle-press-side", "handle-press", "handle-pull-side", "handle-pull", "lever-pull", "peg-insert-side",
        "peg-unplug-side", "pick-out-of-hole", "pick-place", "pick-place-wall", "plate-slide", "plate-slide-side",
        "plate-slide-back", "plate-slide-back-side", "push-back", "push", "push-wall", "reach", "reach-wall",
        "shelf-place", "soccer", "stick-push", "stick-pull", "sweep-into", "sweep", "window-open",
        "window-close", "bin-picking", "box-close", "door-lock", "door-unlock", "hand-insert",
    )
)
MYOSUITE_TASKS: tuple[str, ...] = (
    "myo-reach", "myo-reach-hard", "myo-pose", "myo-pose-hard", "myo-obj-hold", "myo-obj-hold-hard",
    "myo-key-turn", "myo-key-turn-hard", "myo-pen-twirl", "myo-pen-twirl-hard",
)
MANISKILL_TASKS: tuple[str, ...] = ("lift-cube", "pick-cube", "stack-cube", "pick-ycb", "turn-faucet")

PAPER_TASKS: tuple[str, ...] = DMC_TASKS + METAWORLD_TASKS + MANISKILL_TASKS + MYOSUITE_TASKS

MT30: tuple[str, ...] = (
    "walker-stand", "walker-walk", "walker-run", "cheetah-run", "reacher-easy", "reacher-hard", "acrobot-swingup",
    "pendulum-swingup", "cartpole-balance", "cartpole-balance-sparse", "cartpole-swingup",
    "cartpole-swingup-sparse", "cup-catch", "finger-spin", "finger-turn-easy", "finger-turn-hard", "fish-swim",
    "hopper-stand", "hopper-hop", "walker-walk-backwards", "walker-run-backwards", "cheetah-run-backwards",
    "cheetah-run-front", "cheetah-run-back", "cheetah-jump", "hopper-hop-backwards", "reacher-three-easy",
    "reacher-three-hard", "cup-spin", "pendulum-spin",
)
# mt80 = mt30 (ids 0-29) followed by the 50 Meta-World tasks in this order (spec §5).
MT80: tuple[str, ...] = MT30 + METAWORLD_TASKS
TASK_SETS: dict[str, tuple[str, ...]] = {"mt30": MT30, "mt80": MT80}

# (obs dim, action dim) of the state-based tasks of the task sets (spec §5, verified there on the official envs).
_DIMS_BY_PREFIX: dict[str, tuple[int, int]] = {
    "walker": (24, 6), "cheetah": (17, 6), "reacher-easy": (6, 2), "reacher-hard": (6, 2),
    "reacher-three": (8, 3), "acrobot": (6, 1), "pendulum": (3, 1), "cartpole": (5, 1), "cup": (8, 2),
    "finger-spin": (9, 2), "finger-turn": (12, 2), "fish": (24, 5), "hopper": (15, 4), "mw-": (39, 4),
    "dog": (223, 38), "humanoid": (67, 21), "quadruped": (78, 12),
}


def task_dims(task: str) -> tuple[int, int]:
    """Static (obs_dim, action_dim) of a task of the paper's task sets (state observations)."""
    best = max((p for p in _DIMS_BY_PREFIX if task.startswith(p)), key=len, default=None)
    if best is None:
        raise KeyError(f"no static dimensions known for task {task!r}")
    return _DIMS_BY_PREFIX[best]


def task_set_facts(name: str) -> dict:
    """Facts of a multitask set: task list, per-task dims, padded obs/action dims and episode lengths."""
    tasks = TASK_SETS[name]
    dims = [task_dims(t) for t in tasks]
    return {
        "tasks": list(tasks),
        "obs_dims": [d[0] for d in dims],
        "action_dims": [d[1] for d in dims],
        "obs_dim": max(d[0] for d in dims),
        "action_dim": max(d[1] for d in dims),
        # agent steps per episode: DMControl 500, Meta-World 100 (spec §2.11)
        "episode_lengths": [100 if t.startswith("mw-") else 500 for t in tasks],
    }


def task_index(tasks: tuple[str, ...] | list[str], task: int | str) -> int:
    """Id of a task (a name or an id, as int or digit string) within the task list of a set; ValueError naming
    close matches or the valid id range otherwise."""
    n = len(tasks)
    if isinstance(task, str) and not task.strip().lstrip("-").isdigit():
        name = task.strip()
        if name not in tasks:
            import difflib

            close = difflib.get_close_matches(name, tasks, n=3)
            hint = f" Did you mean: {', '.join(close)}?" if close else ""
            raise ValueError(f"task {name!r} is not in this set of {n} tasks.{hint}")
        return list(tasks).index(name)
    i = int(task)
    if not 0 <= i < n:
        raise ValueError(f"task id {i} is out of range for a set of {n} tasks (0..{n - 1})")
    return i


def task_list(tasks: tuple[str, ...] | list[str], text: str) -> list[int]:
    """Ids of a comma-separated list of task names or ids (``eval_tasks=mw-reach,3``)."""
    return [task_index(tasks, t) for t in text.split(",") if t.strip()]
