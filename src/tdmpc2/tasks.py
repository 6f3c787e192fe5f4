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
    """Facts of a task set (mt30, mt80 or ``set:...``) known without building an env: task list, per-task dims,
    padded obs/action dims and episode lengths. KeyError naming the tasks without static facts (tasks of other
    domains than DMControl and Meta-World: :func:`tdmpc2.envs.multitask.set_facts` reads theirs from the envs)."""
    tasks = set_tasks(name)
    facts = [static_task_facts(t) for t in tasks]
    unknown = [t for t, f in zip(tasks, facts, strict=True) if f is None]
    if unknown:
        raise KeyError(f"no static dimensions known for tasks {unknown} of {set_label(name)}: their envs tell")
    known = [f for f in facts if f is not None]
    return {
        "tasks": list(tasks),
        "obs_dims": [f[0] for f in known],
        "action_dims": [f[1] for f in known],
        "obs_dim": max(f[0] for f in known),
        "action_dim": max(f[1] for f in known),
        # agent steps per episode: DMControl 500, Meta-World 100 (spec §2.11)
        "episode_lengths": [f[2] for f in known],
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


# --- task sets of your own (``task=set:...``) -------------------------------------------------------------------

SET_PREFIX = "set:"
# Episode length in agent steps (after action repeat) of the domains whose tasks have static facts (spec §2.11).
_DMC_EPISODE_LENGTH = 500
_METAWORLD_EPISODE_LENGTH = 100


class TaskSetError(ValueError):
    """A task set that cannot be read: the message names the entry (and file line) that is wrong."""


def is_task_set(name: str) -> bool:
    """Whether ``name`` names a task set: ``mt30``, ``mt80`` or one of your own, ``set:<task>,<task>,...`` or
    ``set:<file>``."""
    return name in TASK_SETS or name.startswith(SET_PREFIX)


def is_custom_set(name: str) -> bool:
    """Whether ``name`` is a task set of your own (``set:...``)."""
    return name.startswith(SET_PREFIX)


def _set_entries(body: str) -> tuple[list[tuple[str, str]], str | None]:
    """The (task name, where it was written) entries of the text after ``set:``, and the file they come from.

    A text without a comma that names an existing file (or ends in ``.txt``) is a file of one task per line with
    ``#`` comments; anything else is a comma-separated list of task names.
    """
    from pathlib import Path

    text = body.strip()
    if "," not in text and (Path(text).is_file() or text.endswith(".txt")):
        path = Path(text)
        if not path.is_file():
            raise TaskSetError(f"task set file {text!r} does not exist (task=set:<file> reads one task per line)")
        entries = []
        for number, line in enumerate(path.read_text().splitlines(), 1):
            for item in line.split("#", 1)[0].split(","):
                if item.strip():
                    entries.append((item.strip(), f"{text}, line {number}"))
        return entries, text
    items = [t.strip() for t in text.split(",")]
    return [(t, f"entry {i + 1}") for i, t in enumerate(items) if t], None


def set_tasks(name: str) -> tuple[str, ...]:
    """The task names of any task set, in task-id order (the id of a task is its position): ``mt30``, ``mt80``,
    ``set:cartpole-swingup,reacher-easy`` or ``set:path/to/tasks.txt`` (one task per line, ``#`` comments).

    Every name of a set of your own must be a task that ``make_env`` knows (any domain: DMControl, Meta-World,
    ``gym/<id>``, ``dmc/<domain>-<task>``, registered or ``module:factory`` envs); an unknown one raises
    TaskSetError with the closest names. Sets cannot be nested and a task cannot be listed twice.
    """
    if name in TASK_SETS:
        return TASK_SETS[name]
    if not is_custom_set(name):
        raise TaskSetError(f"{name!r} is not a task set: use mt30, mt80, set:<task>,<task>,... or set:<file>")
    from .envs.registry import UnknownTaskError, find_domain

    entries, source = _set_entries(name[len(SET_PREFIX):])
    if not entries:
        what = f"file {source!r} lists" if source else f"{name!r} lists"
        raise TaskSetError(f"task set {what} no tasks: give at least one, e.g. set:cartpole-swingup,reacher-easy")
    seen: dict[str, str] = {}
    for task, where in entries:
        if is_task_set(task):
            raise TaskSetError(f"task set {where}: {task!r} is a task set; sets cannot be nested, list its tasks")
        if task in seen:
            raise TaskSetError(f"task set {where}: {task!r} is listed twice (first at {seen[task]}); each task "
                               "has one id")
        try:
            find_domain(task)
        except UnknownTaskError as e:
            hint = " (and no file of that name exists)" if source is None and len(entries) == 1 else ""
            raise TaskSetError(f"task set {where}: {e}{hint}") from None
        seen[task] = where
    return tuple(task for task, _ in entries)


def canonical_set_name(name: str) -> str:
    """The name that fully determines a set: ``mt30``/``mt80`` as they are, a set of your own as
    ``set:<task>,<task>,...`` (a ``set:<file>`` is read here, so a run and its checkpoints record the list itself
    and do not depend on the file later)."""
    if name in TASK_SETS:
        return name
    return SET_PREFIX + ",".join(set_tasks(name))


def set_slug(name: str) -> str:
    """A short file-system-safe name of a set for run folders: ``mt30``, ``set-cartpole-swingup+reacher-easy``, or
    for long lists ``set-<N>tasks-<hash of the list>``."""
    if name in TASK_SETS:
        return name
    import hashlib
    import re

    tasks = set_tasks(name)
    joined = "+".join(re.sub(r"[^A-Za-z0-9_.+-]", "_", t) for t in tasks)
    if len(joined) <= 60:
        return f"set-{joined}"
    digest = hashlib.sha1(",".join(tasks).encode()).hexdigest()[:8]
    return f"set-{len(tasks)}tasks-{digest}"


def set_label(name: str) -> str:
    """A name of a set for messages: the name itself, shortened for long lists of your own."""
    if name in TASK_SETS or len(name) <= 80:
        return name
    tasks = set_tasks(name)
    return f"set:{','.join(tasks[:3])},... ({len(tasks)} tasks)"


def describe_set_difference(old: tuple[str, ...] | list[str], new: tuple[str, ...] | list[str],
                            old_label: str = "the checkpoint", new_label: str = "the given set") -> str:
    """What differs between two task lists (task ids are positions, so the order matters too)."""
    old, new = list(old), list(new)
    only_old = [t for t in old if t not in new]
    only_new = [t for t in new if t not in old]
    parts = [f"{old_label} has {len(old)} tasks, {new_label} {len(new)}"]
    if only_old:
        parts.append(f"only in {old_label}: {', '.join(only_old[:8])}{' ...' if len(only_old) > 8 else ''}")
    if only_new:
        parts.append(f"only in {new_label}: {', '.join(only_new[:8])}{' ...' if len(only_new) > 8 else ''}")
    if not only_old and not only_new:
        moved = next(i for i, (a, b) in enumerate(zip(old, new, strict=True)) if a != b)
        parts.append(f"the same tasks in another order (task ids are positions): id {moved} is {old[moved]} in "
                     f"{old_label}, {new[moved]} in {new_label}")
    return "; ".join(parts)


def static_task_facts(task: str) -> tuple[int, int, int] | None:
    """(obs_dim, action_dim, episode_length) of a DMControl or Meta-World task of the paper known without building
    its env (spec §5, §2.11); None for other tasks, whose facts come from their env."""
    if task in DMC_TASKS:
        return (*task_dims(task), _DMC_EPISODE_LENGTH)
    if task in METAWORLD_TASKS:
        return (*task_dims(task), _METAWORLD_EPISODE_LENGTH)
    return None


def task_domain(task: str) -> str:
    """The registry domain of a task name (``dmcontrol``, ``metaworld``, ``gym``, ``custom`` ...); nothing is
    imported but the registry."""
    from .envs.registry import find_domain

    return find_domain(task).name
