"""Finetuning a multitask model online on one task (paper §4 "Few-shot learning", Appendix "Few-shot results"):
``tdmpc2 train task=walker-run finetune=PATH [finetune_task=walker-walk] model_size=19``.

As in the paper, the whole model is finetuned with the default hyperparameters and an initially empty replay
buffer; the maintainers' recipe (upstream issues #53, #64) keeps the model task-conditioned and initialises the new
task's embedding from a semantically similar task of the set, or randomly. The new task is presented like a task of
the set: observations zero-padded to the set's size and the set's action dimension, masked to the task's own.
"""

from __future__ import annotations

import torch

from . import checkpoint as ckpt_io
from . import tasks as T
from .config import Config, ConfigError, mt30_latent

_SET_BY_NUM_TASKS = {len(v): k for k, v in T.TASK_SETS.items()}


def recorded_task_set(ckpt: dict) -> str | None:
    """The task set a checkpoint of ours records: its task (mt30, mt80, or a set of your own as the task list it
    was trained on), or for a finetuned model the set it was finetuned from. None for official checkpoints, which
    record no config."""
    saved = (ckpt.get("config") or {})
    task, source = saved.get("task"), saved.get("finetune_set")
    if isinstance(task, str) and T.is_task_set(task):
        if T.is_custom_set(task):
            # the env spec holds the task list the model was built for (the config's name may be a set:<file>
            # when the config was not made by parse_overrides)
            recorded = (ckpt.get("env_spec") or {}).get("tasks")
            return T.SET_PREFIX + ",".join(recorded) if recorded else T.canonical_set_name(task)
        return task
    if isinstance(source, str) and T.is_task_set(source):
        return T.canonical_set_name(source)
    return None


def resolve_finetune(cfg: Config) -> tuple[Config, dict | None]:
    """Load the checkpoint of ``cfg.finetune`` and fill ``finetune_set``: the set the checkpoint records (ours:
    mt30, mt80 or the task list of a set of your own), or for an official file the set with as many tasks as it has
    task embeddings. Returns the config and the checkpoint (None: no finetuning)."""
    if cfg.finetune is None:
        if cfg.finetune_task is not None:
            raise ConfigError("finetune_task= needs finetune=PATH (the multitask checkpoint to start from)")
        return cfg, None
    if cfg.multitask:
        raise ConfigError(f"finetune= trains one task online; task={T.set_label(cfg.task)} is a task set")
    ckpt = ckpt_io.load_file(cfg.finetune)
    state = ckpt["agent"]["model"]
    if "task_emb.weight" not in state:
        raise ConfigError(f"finetune={cfg.finetune} is a single-task checkpoint (no task embedding): finetune from a "
                          "model trained on a task set (mt30, mt80, set:...), or continue a single-task run with "
                          "resume=true")
    rows = state["task_emb.weight"].shape[0]
    found = recorded_task_set(ckpt)
    if found is None:
        if cfg.finetune_set is not None:
            n = len(T.set_tasks(cfg.finetune_set))
            if n != rows:
                raise ConfigError(f"finetune_set={T.set_label(cfg.finetune_set)} has {n} tasks, but the checkpoint "
                                  f"{cfg.finetune} has {rows} task embeddings")
            return _keep_termination_head(mt30_latent(cfg, cfg.finetune_set), state), ckpt
        found = _SET_BY_NUM_TASKS.get(rows)
        if found is None:
            raise ConfigError(f"finetune={cfg.finetune}: cannot tell which task set it was trained on ({rows} task "
                              "embeddings); give finetune_set=mt30, mt80 or set:<its tasks in id order>")
    if len(T.set_tasks(found)) != rows:
        raise ConfigError(f"finetune={cfg.finetune} has {rows} task embedding(s) but records the set "
                          f"{T.set_label(found)} of {len(T.set_tasks(found))} tasks: a finetuned model has one; "
                          "finetune from the multitask checkpoint it came from")
    if cfg.finetune_set is not None and T.set_tasks(cfg.finetune_set) != T.set_tasks(found):
        diff = T.describe_set_difference(T.set_tasks(found), T.set_tasks(cfg.finetune_set),
                                         new_label=f"finetune_set={T.set_label(cfg.finetune_set)}")
        raise ConfigError(f"finetune_set does not match the set the checkpoint was trained on ({T.set_label(found)}): "
                          f"{diff}")
    return _keep_termination_head(mt30_latent(cfg.replace(finetune_set=found), found), state), ckpt


def _keep_termination_head(cfg: Config, state: dict) -> Config:
    """episodic=none while finetuning means: as the pretrained model, which has a termination head where a task of
    its set can terminate (e.g. a set of your own with a Gymnasium task), so every one of its weights carries over."""
    if cfg.episodic is not None:
        return cfg
    return cfg.replace(episodic=any(k.startswith("termination.") for k in state))


def source_task_id(cfg: Config) -> int | None:
    """Task id in the source set whose embedding initialises the new task's (finetune_task: name or id)."""
    if cfg.finetune_task is None:
        return None
    if cfg.finetune_set is None:
        raise ConfigError(f"finetune_task={cfg.finetune_task!r} needs the set the model was trained on "
                          "(finetune_set, read from the finetune= checkpoint)")
    try:
        return T.task_index(T.set_tasks(cfg.finetune_set), cfg.finetune_task)
    except ValueError as e:
        raise ConfigError(f"finetune_task={cfg.finetune_task!r}: {e}") from None


def load_pretrained(model: torch.nn.Module, ckpt: dict, cfg: Config) -> None:
    """Copy a multitask checkpoint's weights into a one-task ``model``: every tensor except the task embedding
    (one row, taken from ``finetune_task`` or left at its random initialisation) and the action mask (the new
    task's). Shape differences (e.g. another model_size) raise CheckpointError listing them."""
    state = dict(ckpt["agent"]["model"])
    emb = state.pop("task_emb.weight")
    state.pop("action_masks", None)
    own = model.state_dict()
    state["task_emb.weight"] = own["task_emb.weight"].clone()
    state["action_masks"] = own["action_masks"]
    src = source_task_id(cfg)
    if src is not None:
        state["task_emb.weight"][0] = emb[src].to(own["task_emb.weight"].dtype)
    problems = [f"{k}: checkpoint {tuple(v.shape)}, model {tuple(own[k].shape)}" for k, v in state.items()
                if k in own and v.shape != own[k].shape]
    missing = sorted(set(own) - set(state))
    extra = sorted(set(state) - set(own))
    if problems or missing or extra:
        detail = "; ".join(problems[:6] + ([f"missing {missing[:4]}"] if missing else [])
                           + ([f"unexpected {extra[:4]}"] if extra else []))
        raise ckpt_io.CheckpointError(f"finetune={cfg.finetune} does not match this model (built with model_size="
                                      f"{cfg.model_size}; give the size the checkpoint was trained with): {detail}")
    model.load_state_dict(state)
