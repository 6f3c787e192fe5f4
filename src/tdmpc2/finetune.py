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
from .config import Config, ConfigError

_SET_BY_NUM_TASKS = {len(v): k for k, v in T.TASK_SETS.items()}


def resolve_finetune(cfg: Config) -> tuple[Config, dict | None]:
    """Load the checkpoint of ``cfg.finetune`` and fill ``finetune_set`` (from the checkpoint's config, or from the
    number of task embeddings of an official file). Returns the config and the checkpoint (None: no finetuning)."""
    if cfg.finetune is None:
        if cfg.finetune_task is not None:
            raise ConfigError("finetune_task= needs finetune=PATH (the multitask checkpoint to start from)")
        return cfg, None
    if cfg.multitask:
        raise ConfigError(f"finetune= trains one task online; task={cfg.task} is a task set")
    ckpt = ckpt_io.load_file(cfg.finetune)
    state = ckpt["agent"]["model"]
    if "task_emb.weight" not in state:
        raise ConfigError(f"finetune={cfg.finetune} is a single-task checkpoint (no task embedding): finetune from a "
                          "model trained on mt30 or mt80, or continue a single-task run with resume=true")
    saved = (ckpt.get("config") or {}).get("task")
    found = saved if saved in T.TASK_SETS else _SET_BY_NUM_TASKS.get(state["task_emb.weight"].shape[0])
    if found is None:
        raise ConfigError(f"finetune={cfg.finetune}: cannot tell which task set it was trained on; give "
                          "finetune_set=mt30 or finetune_set=mt80")
    if cfg.finetune_set is not None and cfg.finetune_set != found:
        raise ConfigError(f"finetune_set={cfg.finetune_set}, but the checkpoint was trained on {found}")
    return cfg.replace(finetune_set=found), ckpt


def source_task_id(cfg: Config) -> int | None:
    """Task id in the source set whose embedding initialises the new task's (finetune_task: name or id)."""
    if cfg.finetune_task is None:
        return None
    try:
        return T.task_index(T.TASK_SETS[cfg.finetune_set], cfg.finetune_task)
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
