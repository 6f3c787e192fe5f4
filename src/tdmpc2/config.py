"""Configuration: one frozen, flat dataclass whose keys are those of the reference ``config.yaml``.

The reference implementation (nicklashansen/tdmpc2) is driven by Hydra ``key=value`` overrides; we accept the same
keys and values so that its command lines work unchanged (``tdmpc2 train task=dog-run steps=7000000 model_size=5``).
Unlike the reference, the config is never mutated after parsing: facts about the environment come back from
``make_env`` as an :class:`~tdmpc2.envs.EnvSpec`, and derived values (discount, seed steps, planning iterations,
task embedding size) are computed by functions in this module.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
import types
import typing
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from . import tasks as T

__all__ = [
    "MODEL_SIZES",
    "Config",
    "ConfigError",
    "discount_for",
    "parse_overrides",
    "planning_iterations",
    "seed_steps_for",
]


TASK_SETS_NAMES = ("mt30", "mt80")
MULTITASK_BATCH_SIZE = 1024


class ConfigError(ValueError):
    """A bad configuration key or value; the message says what would be valid."""


# Paper, Table "Model configurations" (and spec §1.4). Keys override the architecture fields of Config.
MODEL_SIZES: dict[int, dict[str, int]] = {
    1: dict(enc_dim=256, mlp_dim=384, latent_dim=128, num_enc_layers=2, num_q=2),
    5: dict(enc_dim=256, mlp_dim=512, latent_dim=512, num_enc_layers=2, num_q=5),
    19: dict(enc_dim=1024, mlp_dim=1024, latent_dim=768, num_enc_layers=3, num_q=5),
    48: dict(enc_dim=1792, mlp_dim=1792, latent_dim=768, num_enc_layers=4, num_q=5),
    317: dict(enc_dim=4096, mlp_dim=4096, latent_dim=1376, num_enc_layers=5, num_q=8),
}
MT30_19_LATENT_DIM = 512  # the 19M model's latent size on mt30 (spec §1.3)

# Keys the reference fills in at run time ("???" in its config.yaml). They are facts of the environment or of the
# task set here, so setting them is an error with an explanation rather than a silent override.
DERIVED_KEYS: dict[str, str] = {
    "task_title": "derived from task",
    "multitask": "derived from task (mt30, mt80 and set:... are multitask)",
    "tasks": "derived from task",
    "obs_shape": "read from the environment",
    "action_dim": "read from the environment",
    "episode_length": "read from the environment",
    "obs_shapes": "read from the environments of the task set",
    "action_dims": "read from the environments of the task set",
    "episode_lengths": "read from the environments of the task set",
    "bin_size": "derived as (vmax - vmin) / (num_bins - 1)",
}


@dataclass(frozen=True)
class Config:
    """All settings of a run. Defaults are the paper's hyperparameters (Table "TD-MPC2 hyperparameters") and the
    reference config.yaml; keys marked *ours* are additions of this implementation."""

    # environment
    task: str = "dog-run"
    obs: str = "state"
    # ours: how DMControl frames are rendered (pixel observations and videos). "reference": dm_control's own
    # physics.render with the model's settings (MSAA, shadows, floor reflection), the images the published pixel
    # results were learned on; "fast": without them (about 5-6x cheaper on a CPU renderer, other images).
    render: str = "reference"
    episodic: bool | None = None  # None: on where the task can terminate (ours); reference default false
    num_envs: int = 1  # ours: vectorized collection
    vector_backend: str = "sync"  # ours: num_envs in this process (sync) or one worker process each (async)

    # evaluation
    checkpoint: str | None = None
    eval_episodes: int = 10  # 0: no evaluation (throughput measurements)
    eval_freq: int = 50_000  # agent steps between evaluations (as in the reference; eval.csv logs frames too)
    # ours: episodes of the evaluation at the last step (`steps`); None: eval_episodes. Lets a long run evaluate
    # cheaply along the way and with the published protocol (10 episodes) at its final point.
    final_eval_episodes: int | None = None

    # training
    steps: int = 10_000_000  # agent steps (environment frames = steps * action repeat)
    batch_size: int = 256
    reward_coef: float = 0.1
    value_coef: float = 0.1
    termination_coef: float = 1.0
    consistency_coef: float = 20.0
    rho: float = 0.5
    lr: float = 3e-4
    enc_lr_scale: float = 0.3
    grad_clip_norm: float = 20.0
    tau: float = 0.01
    discount_denom: float = 5.0
    discount_min: float = 0.95
    discount_max: float = 0.995
    buffer_size: int = 1_000_000
    exp_name: str = "default"
    data_dir: str | None = None
    # ours: comma-separated names or ids of the tasks of a set (mt30/mt80) to evaluate; None: all of them
    eval_tasks: str | None = None
    # ours: finetune a multitask model (checkpoint path, ours or official) online on this single task (paper §4
    # "Few-shot learning"); finetune_task: the set's task whose embedding initialises the new task's (None: random);
    # finetune_set: the set the model was trained on (mt30/mt80/set:...), read from the checkpoint when not given.
    finetune: str | None = None
    finetune_task: str | None = None
    finetune_set: str | None = None
    seed_steps: int | None = None  # None: max(1000, 5 * episode_length) agent steps (reference heuristic)

    # planning
    mpc: bool = True
    iterations: int = 6
    num_samples: int = 512
    num_elites: int = 64
    num_pi_trajs: int = 24
    horizon: int = 3
    min_std: float = 0.05
    max_std: float = 2.0
    temperature: float = 0.5
    # ours: test-time regularization of the paper's appendix ("Test-Time Regularization for Offline RL"): planning
    # subtracts u_h = c * |avg_n q_n| * std_n q_n of the Q-ensemble at every step of a trajectory. 0: off (the
    # paper's main results); in the paper's experiment c = 0.01 improved its 19M mt80 model most (and the paper
    # expects it to carry over to other datasets)
    uncertainty_coef: float = 0.0
    uncertainty_train: bool = False  # also penalize when planning to collect data (default: evaluation only)

    # actor
    log_std_min: float = -10.0
    log_std_max: float = 2.0
    entropy_coef: float = 1e-4
    # ours: the policy loss's entropy term. "paper" (the default): the paper-era code's formula (spec §2.3: first
    # commit b67b21c, the code the published curves date from), -A * pre-squash Gaussian log-prob plus the tanh
    # correction at weight 1. "reference": the current reference code's term, in which the tanh correction cancels
    # (spec §2.3, §8.3); on our panel it left the prior's log_std near its maximum with most sampled actions at
    # the bounds (docs/results.md). "squashed": -log pi(a|z) of the tanh-squashed policy (the entropy SAC and the
    # paper's formula mean; about A times smaller, so entropy_coef may need retuning). Upstream issues #44, #76.
    # We follow the spec here, where it and the current reference code differ: it describes what produced the
    # published results.
    entropy: str = "paper"

    # critic
    num_bins: int = 101
    vmin: float = -10.0
    vmax: float = 10.0

    # architecture
    model_size: int | None = None  # one of MODEL_SIZES; None keeps the explicit keys below (= the 5M model)
    num_enc_layers: int = 2
    enc_dim: int = 256
    num_channels: int = 32
    mlp_dim: int = 512
    latent_dim: int = 512
    task_dim: int = 96
    num_q: int = 5
    dropout: float = 0.01
    # ours: where the Q-functions' dropout is active. "paper" (the default): in every Q evaluation, the TD targets'
    # target network and planning included. This is the paper-era code's behaviour (first commit b67b21c, spec
    # §2.1: its functorch ensemble sat outside the module tree, so train()/eval() never reached its Dropout layers)
    # and the paper's description (1% dropout after the first linear layer of each Q-function, no exception).
    # "reference": the current reference code's, active in the value and policy losses only. We follow the spec
    # here, where it and the current reference code differ: it describes what produced the published results.
    q_dropout: str = "paper"
    simnorm_dim: int = 8

    # logging
    wandb_project: str | None = None
    wandb_entity: str | None = None
    wandb_silent: bool = False
    enable_wandb: bool = True  # wandb is used only when wandb_project is also set (the reference tries regardless)
    save_csv: bool = True
    save_video: bool = False  # reference true, but it only takes effect with wandb / evaluate; off for speed on CPU
    save_agent: bool = True
    tensorboard: bool = False  # ours
    progress: bool = True  # ours: progress line with ETA
    work_dir: str | None = None  # None: logs/<task>/<seed>/<exp_name> as in the reference

    # run control (ours)
    seed: int = 1
    device: str = "auto"
    # Fast paths, flags over the same code. "auto" (None for compile) picks per device what BENCHMARKS.md measured
    # to be fastest with the same learning: on a CPU compile=true, plus bfloat16 where the CPU has bf16 matmul
    # instructions; on a GPU float32 eager (not yet measured there). See agent.resolve_fast_path.
    compile: bool | None = None  # reference: true (CUDA graphs)
    dtype: str = "auto"  # compute dtype: auto, float32 or bfloat16 (autocast, float32 master weights)
    # Hand-written C++ LayerNorm + Mish kernels (tdmpc2.kernels; CPU only, built on first use). auto: on with
    # compile on a CPU where they build.
    fused_kernels: bool | None = None
    resume: bool = False
    checkpoint_freq: int | None = None  # agent steps between checkpoints; None: eval_freq
    # The replay buffer is part of the run's state: its rows are memory-mapped files in <run dir>/buffer, written as
    # episodes end, and checkpoints record its index, so resume is exact and a checkpoint costs only the new data.
    # false: in memory only (large pixel runs); a resumed run then starts from an empty buffer (with a warning).
    save_buffer: bool = True
    # ours: a NaN/inf observation, reward or action from an environment: "error" stops the run naming the task,
    # episode and step (after a checkpoint of the state before); "skip_episode" drops that episode with a warning.
    nonfinite: str = "error"
    # ours: data-parallel runs (torchrun): seconds a collective waits for the other ranks before the job stops
    # with an error naming this rank (a rank that hangs; one that dies is reported sooner). PyTorch's default.
    dist_timeout: float = 1800.0
    buffer_sampling: str = "trajectory"  # reference: episode uniform, then start; "window": uniform over windows
    eval_noise: bool = False  # reference evaluate.py quirk: exploration noise during evaluation

    # derived values -------------------------------------------------------------------------------------------
    @property
    def multitask(self) -> bool:
        """mt30, mt80 or a task set of your own (``task=set:a,b,...`` / ``set:<file>``)."""
        return T.is_task_set(self.task)

    @property
    def bin_size(self) -> float:
        return (self.vmax - self.vmin) / (self.num_bins - 1)

    @property
    def task_title(self) -> str:
        return self.task.upper() if self.multitask else self.task.replace("-", " ").title()

    @property
    def effective_task_dim(self) -> int:
        """Task embedding size: 0 single-task; reference rule for multitask (spec §1.3), with the source set's rule
        when finetuning a multitask model. The rule, 96 for mt80 or model sizes 1/317 and 64 otherwise, applies to a
        set of your own (``set:...``) as written: it is not mt80, so 96 at sizes 1 and 317, else 64."""
        task_set = self.task if self.multitask else self.finetune_set
        if task_set is None:
            return 0
        if task_set == "mt80" or self.model_size in (1, 317):
            return 96
        return 64

    @property
    def run_dir(self) -> Path:
        if self.work_dir is not None:
            return Path(self.work_dir)
        task = T.set_slug(self.task) if T.is_custom_set(self.task) else self.task  # no ':' or ',' in folder names
        return Path("logs") / task / str(self.seed) / self.exp_name

    @property
    def steps_per_checkpoint(self) -> int:
        return self.checkpoint_freq if self.checkpoint_freq is not None else self.eval_freq

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def replace(self, **changes: Any) -> Config:
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_saved(cls, saved: dict[str, Any]) -> Config:
        """The configuration recorded by a run (its config.json, or a checkpoint's ``config``): keys of other
        versions that this one does not have are left out, and a key recorded before it existed takes the value
        runs then trained with (:func:`_former_default`), so that evaluating or exporting an older run's
        checkpoint plans as it did."""
        known = {f.name for f in dataclasses.fields(cls)}
        former = {k: _former_default(k, saved) for k in known - saved.keys()}
        return cls(**{k: v for k, v in saved.items() if k in known},
                   **{k: v for k, v in former.items() if v is not None})


CHOICES: dict[str, tuple[Any, ...]] = {
    "obs": ("state", "rgb"),
    "render": ("reference", "fast"),
    "model_size": (None, *MODEL_SIZES),
    "dtype": ("auto", "float32", "bfloat16"),
    "buffer_sampling": ("trajectory", "window"),
    "vector_backend": ("sync", "async"),
    "entropy": ("paper", "reference", "squashed"),
    "q_dropout": ("paper", "reference"),
    "nonfinite": ("error", "skip_episode"),
}

# (low, high, low_inclusive, high_inclusive) for numeric keys.
RANGES: dict[str, tuple[float, float, bool, bool]] = {
    "rho": (0.0, 1.0, False, True),
    "tau": (0.0, 1.0, False, True),
    "lr": (0.0, math.inf, False, False),
    "enc_lr_scale": (0.0, math.inf, True, False),
    "grad_clip_norm": (0.0, math.inf, False, False),
    "discount_min": (0.0, 1.0, True, True),
    "discount_max": (0.0, 1.0, True, True),
    "discount_denom": (0.0, math.inf, False, False),
    "dropout": (0.0, 1.0, True, False),
    "temperature": (0.0, math.inf, False, False),
    "uncertainty_coef": (0.0, math.inf, True, False),
    "min_std": (0.0, math.inf, False, False),
    "max_std": (0.0, math.inf, False, False),
    "entropy_coef": (0.0, math.inf, True, False),
    "dist_timeout": (0.0, math.inf, False, False),
}
POSITIVE_INTS = (
    "eval_freq", "steps", "batch_size", "buffer_size", "iterations", "num_samples", "num_elites",
    "horizon", "num_bins", "num_enc_layers", "enc_dim", "num_channels", "mlp_dim", "latent_dim", "task_dim",
    "num_q", "simnorm_dim", "num_envs", "checkpoint_freq",
)
NONNEGATIVE_INTS = ("num_pi_trajs", "seed_steps", "seed", "eval_episodes", "final_eval_episodes")


# Help for every key: (group, one line of meaning[, how the default reads when it is chosen at run time]).
# `tdmpc2 <command> --help` is generated from this table together with the defaults of Config and CHOICES / RANGES /
# POSITIVE_INTS / NONNEGATIVE_INTS, so the help cannot drift from what the parser accepts (tests/test_cli.py checks
# that every field has an entry).
HELP_GROUPS = ("task and environment", "model", "planning", "optimization", "evaluation and logging", "fast paths",
               "multitask", "run control")
_ENV, _MODEL, _PLAN, _OPT, _EVAL, _FAST, _MT, _RUN = HELP_GROUPS
KEY_HELP: dict[str, tuple[str, ...]] = {
    # task and environment
    "task": (_ENV, "task name (`tdmpc2 tasks`), mt30/mt80 (multitask), a task set of your own set:<task>,<task>,... "
                   "or set:<file> (one task per line, # comments; ids = positions), gym/<id>, "
                   "dmc/<domain>-<task> or module:factory"),
    "obs": (_ENV, "observations: state vector, or rgb (3 stacked 64x64 frames; DMControl only)"),
    "render": (_ENV, "DMControl frames: reference = dm_control's rendering (MSAA, shadows, reflections); "
                     "fast = without them (~5-6x cheaper on a CPU renderer, other images)"),
    "episodic": (_ENV, "termination head and termination-aware targets and planning",
                 "none: on where the task can terminate"),
    "num_envs": (_ENV, "collect from N environments (seeds seed+i) with one batched planning call per step"),
    "vector_backend": (_ENV, "num_envs in this process (sync) or one subprocess each (async, for slow simulators)"),
    # model
    "model_size": (_MODEL, "parameter count in millions; sets the architecture keys below (explicit keys win)",
                   "none: the architecture keys as given, by default the 5M model"),
    "num_enc_layers": (_MODEL, "encoder layers (state observations)"),
    "enc_dim": (_MODEL, "encoder hidden width"),
    "num_channels": (_MODEL, "conv encoder channels (obs=rgb; latent_dim must be num_channels x 16)"),
    "mlp_dim": (_MODEL, "hidden width of dynamics, reward, termination, policy and Q networks"),
    "latent_dim": (_MODEL, "latent state size"),
    "task_dim": (_MODEL, "multitask: task embedding size (the reference rule applies: 96 for mt80 and sizes 1/317, "
                         "else 64; a set:... is not mt80: 96 at sizes 1/317, else 64)"),
    "num_q": (_MODEL, "Q-functions in the ensemble, at least 2 (targets use the minimum of two random ones)"),
    "dropout": (_MODEL, "dropout in the Q-functions' first layer"),
    "q_dropout": (_MODEL, "where Q dropout is active: paper (every Q evaluation, TD targets and planning included, "
                          "as in the paper-era code), reference (the value and policy losses only)"),
    "simnorm_dim": (_MODEL, "SimNorm group size of the latent state"),
    "num_bins": (_MODEL, "bins of the two-hot reward and value regression (at least 2)"),
    "vmin": (_MODEL, "lowest bin of the two-hot regression (symlog space)"),
    "vmax": (_MODEL, "highest bin of the two-hot regression (symlog space)"),
    "log_std_min": (_MODEL, "policy log-std lower bound"),
    "log_std_max": (_MODEL, "policy log-std upper bound"),
    # planning
    "mpc": (_PLAN, "plan with MPPI (true) or act with the policy prior alone (false)"),
    "iterations": (_PLAN, "MPPI iterations (+2 for action spaces with 20 or more dimensions)"),
    "num_samples": (_PLAN, "MPPI trajectories per iteration, policy trajectories included"),
    "num_elites": (_PLAN, "elite trajectories that update the sampling distribution"),
    "num_pi_trajs": (_PLAN, "trajectories sampled from the policy prior"),
    "horizon": (_PLAN, "planning horizon, also the length of the training sub-trajectories"),
    "min_std": (_PLAN, "lower bound of the MPPI standard deviation"),
    "max_std": (_PLAN, "upper bound and initial value of the MPPI standard deviation"),
    "temperature": (_PLAN, "MPPI weighting exp(temperature x (value - max value))"),
    "uncertainty_coef": (_PLAN, "test-time regularization c (paper appendix): planning subtracts "
                                "c x |mean Q| x std Q of the Q-ensemble at each step; 0: off, 0.01: the paper's"),
    "uncertainty_train": (_PLAN, "apply uncertainty_coef also when planning to collect data (false: evaluation only)"),
    # optimization
    "steps": (_OPT, "agent steps of online training (frames = steps x action repeat); updates when offline"),
    "batch_size": (_OPT, "sub-trajectories per update (task sets: 1024 unless given)"),
    "reward_coef": (_OPT, "weight of the reward loss"),
    "value_coef": (_OPT, "weight of the value (Q) loss"),
    "termination_coef": (_OPT, "weight of the termination loss (episodic)"),
    "consistency_coef": (_OPT, "weight of the latent consistency loss"),
    "rho": (_OPT, "temporal decay of the loss weights over the horizon"),
    "lr": (_OPT, "Adam learning rate of the world model and the policy"),
    "enc_lr_scale": (_OPT, "encoder learning rate = lr x enc_lr_scale"),
    "grad_clip_norm": (_OPT, "gradient norm clip (world model and policy separately)"),
    "tau": (_OPT, "Polyak rate of the target Q-functions and of the Q scale"),
    "discount_denom": (_OPT, "discount heuristic: gamma = (L/denom - 1) / (L/denom), L the episode length"),
    "discount_min": (_OPT, "lower clip of the discount heuristic"),
    "discount_max": (_OPT, "upper clip of the discount heuristic"),
    "buffer_size": (_OPT, "replay capacity in transitions (capped by steps)"),
    "seed_steps": (_OPT, "agent steps of random actions before the first update",
                   "none: max(1000, 5 x episode length)"),
    "buffer_sampling": (_OPT, "trajectory = the reference's (episode, then start); window = uniform over windows"),
    "entropy_coef": (_OPT, "weight of the policy entropy bonus"),
    "entropy": (_OPT, "entropy term: paper (the paper-era code's, which made the published curves), reference "
                      "(the current reference code's, tanh correction cancelled), squashed (-log pi of the squashed "
                      "policy)"),
    # evaluation and logging
    "checkpoint": (_EVAL, "evaluate: the checkpoint file (ours or an official one)"),
    "eval_episodes": (_EVAL, "episodes per evaluation (per task for task sets); 0 = no evaluation"),
    "eval_freq": (_EVAL, "agent steps between evaluations (updates when offline)"),
    "final_eval_episodes": (_EVAL, "episodes of the evaluation at the last step", "none: eval_episodes"),
    "eval_noise": (_EVAL, "keep exploration noise in evaluation (the reference evaluate.py quirk)"),
    "save_video": (_EVAL, "mp4 of the first episode of every evaluation in <run dir>/videos (and TensorBoard/W&B)"),
    "save_csv": (_EVAL, "write eval.csv and train.csv"),
    "save_agent": (_EVAL, "write checkpoints (models/checkpoint.pt, models/final.pt)"),
    "tensorboard": (_EVAL, "TensorBoard logs in <run dir>/tb"),
    "progress": (_EVAL, "progress lines with ETA (training, evaluation, dataset loading)"),
    "wandb_project": (_EVAL, "Weights & Biases project (W&B logging is on when this is set)"),
    "wandb_entity": (_EVAL, "Weights & Biases entity"),
    "wandb_silent": (_EVAL, "silence W&B's console output"),
    "enable_wandb": (_EVAL, "allow W&B logging (needs wandb_project too)"),
    "exp_name": (_EVAL, "experiment name, part of the run dir and the W&B group"),
    "work_dir": (_EVAL, "run dir", "none: logs/<task>/<seed>/<exp_name>"),
    # fast paths
    "device": (_FAST, "torch device; auto = CUDA when available, else the CPU"),
    "compile": (_FAST, "torch.compile of planning and the update losses (first compile 1-3 min, cached)",
                "auto: true on a CPU, false on a GPU"),
    "dtype": (_FAST, "compute dtype; bfloat16 = autocast with float32 weights; auto = bfloat16 on a CPU with bf16 "
                     "instructions when compiling, else float32"),
    "fused_kernels": (_FAST, "our C++ LayerNorm+Mish/SimNorm kernels on the CPU (built once, ~10 s)",
                      "auto: on with compile on an AVX-512/AVX2 CPU"),
    # multitask
    "data_dir": (_MT, "task sets: folder of the dataset's *.pt chunks, or of a dataset made by `tdmpc2 dataset "
                      "convert/export` (memory-mapped) (offline training)"),
    "eval_tasks": (_MT, "task sets: comma-separated names or ids of the tasks to evaluate", "none: all"),
    "finetune": (_MT, "finetune this multitask checkpoint online on task"),
    "finetune_task": (_MT, "finetune: the set's task whose embedding initialises the new task's",
                      "none: random"),
    "finetune_set": (_MT, "finetune: the set the model was trained on (mt30, mt80 or set:...)",
                     "none: read from the checkpoint"),
    # run control
    "seed": (_RUN, "random seed (environments, networks, sampling)"),
    "resume": (_RUN, "continue from <run dir>/models/checkpoint.pt"),
    "checkpoint_freq": (_RUN, "agent steps between checkpoints (also written on Ctrl-C / SIGTERM)",
                        "none: eval_freq"),
    "save_buffer": (_RUN, "keep the replay buffer on disk in <run dir>/buffer, appended as episodes end (exact "
                          "resume); false: in memory only, a resumed run starts from an empty buffer"),
    "nonfinite": (_RUN, "a NaN/inf observation, reward or action from the environment: error (stop, naming task, "
                        "episode and step) or skip_episode (drop that episode with a warning)"),
    "dist_timeout": (_RUN, "several processes (torchrun): seconds to wait for the other ranks at a collective before "
                           "the job stops with an error"),
}

_ARITH = re.compile(r"^\s*(-?[\d_.eE+]+)\s*([+\-*/])\s*(-?[\d_.eE+]+)\s*$")
_NONE = {"none", "null", "???", "~", ""}
AUTO_KEYS = {"compile", "fused_kernels"}  # keys where "auto" means None (chosen at run time)
_TRUE = {"true", "1", "yes", "on"}
_FALSE = {"false", "0", "no", "off"}


def _base_types(annotation: Any) -> tuple[type, ...]:
    tp = eval(annotation, vars(typing)) if isinstance(annotation, str) else annotation
    if isinstance(tp, types.UnionType) or typing.get_origin(tp) is typing.Union:
        return tuple(t for t in typing.get_args(tp))
    return (tp,)


def _parse_number(text: str, want: type) -> int | float:
    """Parse an int/float, accepting 1e6, 7_000_000 and a single binary operation such as 5*1000000
    (the reference evaluates such expressions too, but with eval; we only do arithmetic)."""
    match = _ARITH.match(text)
    if match:
        a, op, b = float(match[1]), match[2], float(match[3])
        value = {"+": a + b, "-": a - b, "*": a * b, "/": a / b if b else math.nan}[op]
    else:
        value = float(text.replace("_", ""))
    if want is int:
        if not math.isfinite(value) or value != int(value):
            raise ValueError(f"{text!r} is not an integer")
        return int(value)
    return value


def _coerce(key: str, text: str, annotation: Any) -> Any:
    allowed = _base_types(annotation)
    low = text.strip().lower()
    if type(None) in allowed and (low in _NONE or (key in AUTO_KEYS and low == "auto")):
        return None
    for tp in allowed:
        if tp is bool:
            if low in _TRUE:
                return True
            if low in _FALSE:
                return False
            raise ConfigError(f"{key}={text!r}: expected a boolean (true or false)")
        if tp in (int, float):
            try:
                return _parse_number(text, tp)
            except ValueError:
                kind = "an integer" if tp is int else "a number"
                raise ConfigError(f"{key}={text!r}: expected {kind}") from None
        if tp is str:
            return text
    raise ConfigError(f"{key}={text!r}: cannot parse")


def _closest(key: str, candidates: list[str]) -> str:
    close = difflib.get_close_matches(key, candidates, n=3, cutoff=0.5)
    return f" Did you mean: {', '.join(close)}?" if close else ""


def validate(cfg: Config) -> Config:
    """Check ranges and cross-key constraints; raise ConfigError naming the allowed values."""
    for key, allowed in CHOICES.items():
        if getattr(cfg, key) not in allowed:
            shown = ", ".join(str(a) for a in allowed if a is not None)
            raise ConfigError(f"{key}={getattr(cfg, key)!r} is not allowed; choose one of: {shown}")
    for key, (lo, hi, lo_inc, hi_inc) in RANGES.items():
        v = getattr(cfg, key)
        ok = (v >= lo if lo_inc else v > lo) and (v <= hi if hi_inc else v < hi)
        if not ok:
            interval = f"{'[' if lo_inc else '('}{lo}, {hi}{']' if hi_inc else ')'}"
            raise ConfigError(f"{key}={v} is out of range; allowed: {interval}")
    for key in POSITIVE_INTS:
        v = getattr(cfg, key)
        if v is not None and v < 1:
            raise ConfigError(f"{key}={v} must be a positive integer (>= 1)")
    for key in NONNEGATIVE_INTS:
        v = getattr(cfg, key)
        if v is not None and v < 0:
            raise ConfigError(f"{key}={v} must be >= 0")
    if cfg.num_bins < 2:
        raise ConfigError(f"num_bins={cfg.num_bins} must be >= 2 (two-hot regression needs at least two bins)")
    if cfg.vmin >= cfg.vmax:
        raise ConfigError(f"vmin={cfg.vmin} must be smaller than vmax={cfg.vmax}")
    if cfg.min_std > cfg.max_std:
        raise ConfigError(f"min_std={cfg.min_std} must be <= max_std={cfg.max_std}")
    if cfg.discount_min > cfg.discount_max:
        raise ConfigError(f"discount_min={cfg.discount_min} must be <= discount_max={cfg.discount_max}")
    if cfg.log_std_min >= cfg.log_std_max:
        raise ConfigError(f"log_std_min={cfg.log_std_min} must be smaller than log_std_max={cfg.log_std_max}")
    if cfg.num_pi_trajs >= cfg.num_samples:
        raise ConfigError(f"num_pi_trajs={cfg.num_pi_trajs} must be smaller than num_samples={cfg.num_samples}")
    if cfg.num_elites > cfg.num_samples:
        raise ConfigError(f"num_elites={cfg.num_elites} must be <= num_samples={cfg.num_samples}")
    if cfg.latent_dim % cfg.simnorm_dim:
        raise ConfigError(
            f"latent_dim={cfg.latent_dim} must be divisible by simnorm_dim={cfg.simnorm_dim} (SimNorm groups)"
        )
    if cfg.num_q < 2:
        raise ConfigError(f"num_q={cfg.num_q} must be >= 2: TD targets use the minimum of two random Q-functions")
    if cfg.obs == "rgb" and cfg.latent_dim != cfg.num_channels * 16:
        raise ConfigError(
            f"obs=rgb: the conv encoder outputs num_channels*4*4 = {cfg.num_channels * 16} features, so latent_dim "
            f"must equal that (got latent_dim={cfg.latent_dim}"
            + (f", the model_size={cfg.model_size} preset's" if cfg.model_size is not None else "")
            + "). The paper's pixel runs use the default 5M model (model_size=5, latent_dim 512); the reference "
            "cannot run pixels at model_size=1 or 317 either"
        )
    if cfg.obs == "rgb" and cfg.multitask:
        raise ConfigError("obs=rgb is not supported for multitask task sets (mt30/mt80/set:...): they are state-based")
    if cfg.finetune_set is not None and not T.is_task_set(cfg.finetune_set):
        raise ConfigError(f"finetune_set={cfg.finetune_set!r} is not allowed; choose mt30, mt80, "
                          "set:<task>,<task>,... or set:<file>")
    dev = cfg.device
    if not (dev in ("auto", "cpu", "cuda", "mps") or re.fullmatch(r"cuda:\d+", dev)):
        raise ConfigError(f"device={dev!r} is not allowed; choose auto, cpu, cuda or cuda:N")
    return cfg


def parse_overrides(args: list[str] | tuple[str, ...] = (), base: Config | None = None, **kwargs: Any) -> Config:
    """Build a Config from ``key=value`` strings (reference/Hydra style) and keyword overrides.

    ``model_size`` fills the architecture keys from :data:`MODEL_SIZES`; keys given explicitly win over the preset
    (the reference lets the preset win; we let the user's explicit choice win and say so here). For the
    mt30 task set with model_size=19 the latent size is 512, as in the reference.
    """
    known = {f.name: f for f in fields(Config)}
    values: dict[str, Any] = {}
    for arg in args:
        arg = arg.removeprefix("--").removeprefix("+")
        if "=" not in arg:
            raise ConfigError(f"expected key=value, got {arg!r}")
        key, text = arg.split("=", 1)
        key = key.strip()
        if key in DERIVED_KEYS:
            raise ConfigError(f"{key} cannot be set: it is {DERIVED_KEYS[key]}")
        if key not in known:
            raise ConfigError(f"unknown key {key!r}.{_closest(key, list(known))}")
        values[key] = _coerce(key, text, known[key].type)
    for key, value in kwargs.items():
        if key not in known:
            raise ConfigError(f"unknown key {key!r}.{_closest(key, list(known))}")
        values[key] = value
    for key in ("task", "finetune_set"):
        if isinstance(values.get(key), str) and T.is_custom_set(values[key]):
            # A set of your own is recorded as its task list (a set:<file> is read now), so the run, its config.json
            # and checkpoints do not depend on the file later; unknown names fail here with the closest ones.
            try:
                values[key] = T.canonical_set_name(values[key])
            except T.TaskSetError as e:
                raise ConfigError(f"{key}={values[key]}: {e}") from None
    base = base or Config()
    size = values.get("model_size")  # a preset applies when model_size is given, not from an earlier base config
    if size is not None and size in MODEL_SIZES:
        preset = dict(MODEL_SIZES[size])
        if any(_mt30_19m(values.get(k, getattr(base, k)), size) for k in ("task", "finetune_set")):
            preset["latent_dim"] = MT30_19_LATENT_DIM
        preset.update({k: v for k, v in values.items() if k in preset})
        values = {**values, **preset}
    if T.is_task_set(values.get("task", base.task)) and "batch_size" not in values \
            and base.batch_size == Config.batch_size:
        # Paper §4: the multitask models use a 4x larger batch (1024); the reference code keeps 256 unless
        # batch_size=1024 is given (as its README's multitask command does). We follow the paper.
        values["batch_size"] = MULTITASK_BATCH_SIZE
    return validate(dataclasses.replace(base, **values))


def _mt30_19m(task_set: str | None, model_size: int | None) -> bool:
    """Whether the reference's exception to the 19M preset applies: the mt30 set at model_size 19 (spec §1.3)."""
    return task_set == "mt30" and model_size == 19


def mt30_latent(cfg: Config, task_set: str | None) -> Config:
    """The reference's exception to the 19M preset for mt30 (spec §1.3): latent_dim 512 instead of 768. For
    finetuning, whose set is known only once the checkpoint is read: ``cfg`` with that latent size when
    ``task_set`` is mt30, the model size 19 and the latent size the preset's (an explicit other one is kept)."""
    if _mt30_19m(task_set, cfg.model_size) and cfg.latent_dim == MODEL_SIZES[19]["latent_dim"]:
        return cfg.replace(latent_dim=MT30_19_LATENT_DIM)
    return cfg


def discount_for(cfg: Config, episode_length: int) -> float:
    """Discount heuristic (paper §"Heuristics", spec §2.11): gamma = clip((L/5 - 1) / (L/5), 0.95, 0.995)
    with L the episode length in agent steps (after action repeat): 500 -> 0.99, 100 -> 0.95."""
    frac = episode_length / cfg.discount_denom
    return float(min(max((frac - 1) / frac, cfg.discount_min), cfg.discount_max))


def seed_steps_for(cfg: Config, episode_length: int) -> int:
    """Random-action seed phase in agent steps: max(1000, 5 * episode_length) unless set explicitly."""
    if cfg.seed_steps is not None:
        return cfg.seed_steps
    return max(1000, 5 * episode_length)


def planning_iterations(cfg: Config, action_dim: int) -> int:
    """MPPI iterations: +2 for high-dimensional action spaces (A >= 20), as in the reference."""
    return cfg.iterations + 2 * int(action_dim >= 20)


# Keys that choose how this machine computes (device, compile, dtype, fused kernels): a run records them resolved
# for the machine it ran on (dtype=bfloat16 on a CPU with bf16 instructions), so a checkpoint evaluated or exported
# elsewhere takes them from the command line (default auto), never from its record.
FAST_KEYS: tuple[str, ...] = tuple(key for key, (group, *_) in KEY_HELP.items() if group == _FAST)


# Keys that define what a run learns (its task and environment, model, planning and optimization): a resumed run
# keeps its own recorded values of these unless the command line gives them again (with_run_settings), so that a
# default changed by a later version cannot change a run in the middle. Not among them: steps (a run may be
# lengthened), the collection layout (num_envs, vector_backend), evaluation, logging, fast paths and run control.
RUN_KEYS: tuple[str, ...] = (
    *(key for key, (group, *_) in KEY_HELP.items()
      if group in (_ENV, _MODEL, _PLAN, _OPT) and key not in ("steps", "num_envs", "vector_backend")),
    "finetune_set",  # a finetuning run's model has the set's task embedding and padded action size
)


def _former_default(key: str, saved: dict[str, Any]) -> Any:
    """What a run recorded before ``key`` existed trained with (the behaviour of the version that wrote it), or
    None where the key has always been recorded."""
    if key in ("entropy", "q_dropout"):
        return "reference"
    if key == "render":  # pixel frames were rendered without MSAA, shadows and reflections before the key existed
        return "fast" if saved.get("obs") == "rgb" else "reference"
    return None


def given_keys(args: list[str] | tuple[str, ...]) -> set[str]:
    """The keys a ``key=value`` command line sets, with the architecture keys that a ``model_size`` preset sets
    (``model_size=none`` sets no preset)."""
    pairs = [arg.removeprefix("--").removeprefix("+").split("=", 1) for arg in args if "=" in arg]
    keys = {k.strip() for k, _ in pairs}
    sizes = [v.strip() for k, v in pairs if k.strip() == "model_size"]
    if sizes and sizes[-1].isdigit() and int(sizes[-1]) in MODEL_SIZES:
        keys |= set(MODEL_SIZES[int(sizes[-1])])
    return keys


def changed_keys(cfg: Config) -> set[str]:
    """The :data:`RUN_KEYS` keys whose values in ``cfg`` differ from what :func:`parse_overrides` gives for its task
    and model size alone: the keys a Python caller evidently set, for :func:`tdmpc2.train.train` without ``given``.
    A key set to its default value cannot be told from one left alone, so it counts as not given."""
    plain = parse_overrides([], task=cfg.task, model_size=cfg.model_size, finetune_set=cfg.finetune_set)
    keys = {key for key in RUN_KEYS if getattr(cfg, key) != getattr(plain, key)} | {"task"}
    if cfg.finetune_set != Config.finetune_set:  # set, it shaped `plain` too (its task embedding, the mt30 preset)
        keys.add("finetune_set")
    if cfg.model_size is not None:  # a preset chosen (the default is none): it and its architecture keys are given
        keys |= {"model_size", *MODEL_SIZES.get(cfg.model_size, {})}
    return keys


def with_run_settings(cfg: Config, saved: dict[str, Any], given: set[str]) -> tuple[Config, list[str]]:
    """``cfg`` with a run's own recorded values (``saved``: its config.json or checkpoint config) of every
    :data:`RUN_KEYS` key that the command line did not give (``given``, :func:`given_keys`); and ``key=value`` for
    each value so kept that differs from ``cfg``'s. A key recorded before it existed takes the value runs then
    trained with (:func:`_former_default`)."""
    keep: dict[str, Any] = {}
    for key in RUN_KEYS:  # every one a Config field (KEY_HELP covers them all: tests/test_cli.py)
        if key in given:
            continue
        value = saved[key] if key in saved else _former_default(key, saved)
        if (key in saved or value is not None) and value != getattr(cfg, key):
            keep[key] = value
    if not keep:
        return cfg, []
    merged = dataclasses.replace(cfg, **keep)
    if ("task" in keep or "finetune_set" in keep) and "latent_dim" not in keep:
        # the mt30 exception to the 19M preset, for a task set taken from the record (the preset saw the default)
        merged = mt30_latent(merged, merged.task if merged.multitask else merged.finetune_set)
    try:
        merged = validate(merged)
    except ConfigError as e:
        raise ConfigError(f"{e} (with the run's own recorded " + ", ".join(f"{k}={v}" for k, v in keep.items())
                          + "; give a key on the command line to override its recorded value)") from None
    return merged, [f"{k}={v}" for k, v in keep.items()]
