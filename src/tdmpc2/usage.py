"""Command-line help, generated from the configuration's own definitions.

Every key's line comes from :data:`tdmpc2.config.KEY_HELP` (group and meaning), the defaults of
:class:`~tdmpc2.config.Config` and the checks the parser applies (:data:`~tdmpc2.config.CHOICES`,
:data:`~tdmpc2.config.RANGES`, :data:`~tdmpc2.config.POSITIVE_INTS`, :data:`~tdmpc2.config.NONNEGATIVE_INTS`),
so ``tdmpc2 train --help`` shows exactly what ``tdmpc2 train key=value`` accepts. This module imports no torch:
help answers at once.
"""

from __future__ import annotations

import math
import textwrap
from dataclasses import fields
from typing import NamedTuple

from .config import (
    AUTO_KEYS,
    CHOICES,
    DERIVED_KEYS,
    HELP_GROUPS,
    KEY_HELP,
    NONNEGATIVE_INTS,
    POSITIVE_INTS,
    RANGES,
    Config,
    _base_types,
)

HELP_FLAGS = ("-h", "--help", "help")
WIDTH = 118


class ExtraKey(NamedTuple):
    """A key a command takes besides the configuration's (``tdmpc2 bench repeats=...``)."""

    default: int | float | str | None
    allowed: str
    meaning: str


# Keys of `tdmpc2 bench` that are not configuration keys (bench.main parses them with these defaults).
BENCH_KEYS: dict[str, ExtraKey] = {
    "repeats": ExtraKey(10, "integer >= 1", "timed calls per measurement (the median is reported)"),
    "loop_steps": ExtraKey(0, "integer >= 0", "also time this many agent steps of the real training loop after "
                                              "one seed episode (0: no loop; give at least two episodes)"),
    "profile": ExtraKey(0, "integer >= 0", "also profile 3 planning calls and 3 updates (torch.profiler) and report "
                                           "the N ops with the most own time, per call (0: no profile)"),
}

# Keys of `tdmpc2 embeddings` (it takes no configuration keys; embeddings.main parses these with these defaults).
EMBEDDINGS_KEYS: dict[str, ExtraKey] = {
    "checkpoint": ExtraKey(None, "path", "the checkpoint of a multitask model (ours or an official one); required"),
    "out": ExtraKey(None, "folder or none", "where <checkpoint name>-task-embeddings.png and .csv are written "
                                            "(none: the checkpoint's folder)"),
    "task": ExtraKey(None, "mt30, mt80, set:<task>,<task>,..., set:<file> or none",
                     "the set the model was trained on, for its task names (none: recorded in our checkpoints; an "
                     "official one with 30 or 80 task embeddings is mt30 or mt80)"),
    "perplexity": ExtraKey(30.0, "number > 0", "t-SNE perplexity, clipped to (number of tasks - 1) / 3 for small sets"),
    "seed": ExtraKey(0, "integer >= 0", "t-SNE random_state (the same plot every time)"),
}

# Keys of `tdmpc2 dataset <subcommand>` (no configuration keys; datasets.main parses these with these defaults).
DATASET_KEYS: dict[str, ExtraKey] = {
    "path": ExtraKey(None, "path", "info: the dataset folder, a folder of *.pt chunks or one chunk (or give it "
                                   "positionally)"),
    "src": ExtraKey(None, "path", "convert: the folder of released *.pt chunks (or the first positional argument)"),
    "out": ExtraKey(None, "path", "convert, export: the new dataset folder (convert: or the second positional "
                                  "argument)"),
    "task": ExtraKey(None, "mt30, mt80, set:<task>,... or none", "the task set (export: required; info/convert: "
                                                                 "none = recorded, or inferred from the dims)"),
    "runs": ExtraKey(None, "DIR,DIR,...", "export: finished online runs; each one's saved replay buffer "
                                          "(<run>/buffer, save_buffer=true) and the task in its config.json"),
    "checkpoints": ExtraKey(None, "FILE,FILE,...", "export: single-task checkpoints to roll out with the planner"),
    "episodes": ExtraKey(10, "integer >= 1", "export: episodes rolled out per checkpoint"),
    "seed": ExtraKey(1, "integer >= 0", "export: rollout episode i is reset with seed + i"),
    "explore": ExtraKey("false", "true or false", "export: roll out with the training-time exploration noise "
                                                  "(false: as in evaluation)"),
    "device": ExtraKey("auto", "auto, cpu, cuda, cuda:N or mps", "export: where the rollouts plan"),
    "row_length": ExtraKey("auto", "auto, none or integer >= 2", "export: steps per dataset row; longer episodes "
                                                                 "are cut (auto: the released data's, 501 for mt30 and"
                                                                 " 101 for mt80; none: whole episodes)"),
    "overwrite": ExtraKey("false", "true or false", "convert, export: replace an existing dataset at out"),
    "progress": ExtraKey("true", "true or false", "progress lines on stderr"),
}
_DATASET_SUBKEYS: dict[str, tuple[str, ...]] = {
    "info": ("path", "task", "progress"),
    "convert": ("src", "out", "task", "overwrite", "progress"),
    "export": ("task", "out", "runs", "checkpoints", "episodes", "seed", "explore", "device", "row_length",
               "overwrite", "progress"),
}


def dataset_keys_for(subcommand: str) -> tuple[str, ...]:
    """The keys ``tdmpc2 dataset <subcommand>`` takes."""
    return _DATASET_SUBKEYS[subcommand]


# Keys whose values validate() checks in code rather than through the tables.
ALLOWED_BY_CODE = {"device": "auto, cpu, cuda, cuda:N or mps",
                   "finetune_set": "mt30, mt80, set:<task>,<task>,..., set:<file> or none"}

COMMANDS: dict[str, tuple[str, str, str]] = {
    # command: (usage line, summary, description)
    "train": ("tdmpc2 train key=value ...", "train an agent (online; offline for task sets)",
              "Online training on one task; offline training from data_dir for the task sets mt30/mt80 and sets of "
              "your own, task=set:<task>,<task>,... or task=set:<file> (steps and eval_freq then count updates). "
              "`tdmpc2 key=value ...` is the same."),
    "evaluate": ("tdmpc2 evaluate checkpoint=PATH key=value ...", "evaluate a checkpoint",
                 "Evaluate a checkpoint (ours or an official one): one line per episode with its return, then the "
                 "mean. Keys not given are the checkpoint's own; an official checkpoint needs task and model_size "
                 "(and obs, episodic) on the command line. `eval` is the same command."),
    "describe": ("tdmpc2 describe key=value ...", "architecture and parameter counts",
                 "Print the world model's architecture and parameter counts for a task and model size (nothing is "
                 "trained; the model keys matter, every other key is accepted and ignored)."),
    "bench": ("tdmpc2 bench key=value ...", "speed of planning, updates and the training loop",
              "Speed benchmark: ms per planning call and per update, GFLOP/s against the measured matmul peak, "
              "and optionally agent steps/s of the training loop; one JSON document. task defaults to "
              "cartpole-swingup here."),
    "tasks": ("tdmpc2 tasks", "list the task names and their pip extras",
              "List every task name by domain, with the pip extra each domain needs. Takes no keys."),
    "embeddings": ("tdmpc2 embeddings checkpoint=PATH [out=DIR]", "t-SNE plot of a model's task embeddings",
                   "Draw a 2-D t-SNE of the learned task embeddings of a multitask checkpoint (ours, of mt30, mt80 "
                   "or a set:..., or an official one), coloured by domain and labelled by task, as the paper's "
                   "appendix figure, to <name>-task-embeddings.png; the coordinates go to <name>-task-embeddings.csv "
                   "(task, domain, x, y). Embeddings are taken as the model uses them (rows of norm > 1 scaled to "
                   "1). Needs the plot extra: pip install 'tdmpc2[plot]' (matplotlib, scikit-learn)."),
}
COMMANDS["dataset"] = (
    "tdmpc2 dataset {info PATH | convert SRC DST | export task=SET out=DIR runs=...} key=value ...",
    "check, convert and export multitask datasets",
    "Datasets for offline training (tdmpc2 train task=SET data_dir=DIR). `info PATH` checks a dataset or *.pt "
    "chunks in full (shapes, dims, task ids and counts per task, row boundaries and lengths, NaN/inf) and prints a "
    "summary; exit status 1 when a check fails. Non-zero values in padded dims are a warning (training uses the "
    "values as they are, as the reference does). `convert SRC DST` turns released *.pt "
    "chunks into the memory-mapped layout, which training reads without loading it into memory. `export` makes a "
    "dataset of a task set from finished online runs (their saved replay buffers) and/or fresh rollouts of "
    "checkpoints, with obs and actions zero-padded to the set's dims and the set's task ids.")
COMMANDS["buffer"] = (
    "tdmpc2 buffer {pack RUN_DIR | unpack RUN_DIR [workers=N]}",
    "carry a pixel run's replay buffer without its frames",
    "A DMControl pixel run (obs=rgb, save_buffer=true) keeps one frame per agent step in RUN_DIR/buffer/obs.bin, "
    "hundreds of MB. `pack RUN_DIR` replays every stored episode from its reset seed and actions, checks that "
    "each frame comes out equal, and writes buffer/frames.json (seeds and a hash per episode); the run folder can "
    "then be copied or committed without obs.bin. `unpack RUN_DIR` renders obs.bin again and checks every hash, "
    "with workers=N processes (default: one per CPU core); resume=true does it by itself when obs.bin is "
    "missing. Needs the same renderer (MUJOCO_GL) and MuJoCo build as the packing machine: a mismatch is an "
    "error, never different frames. Packing again replays only the new episodes.")
ALIASES = {"eval": "evaluate"}


def _fmt_value(value: object) -> str:
    if value is None:
        return "none"
    if isinstance(value, bool):
        return str(value).lower()
    return str(value)


def default_text(key: str) -> str:
    """The default of ``key`` as it is typed on the command line (``none`` / ``auto`` where chosen at run time)."""
    entry = KEY_HELP[key]
    if len(entry) > 2:
        return entry[2].split(":", 1)[0]
    value = next(f.default for f in fields(Config) if f.name == key)
    if value is None and key in AUTO_KEYS:
        return "auto"
    return _fmt_value(value)


def _number_bound(lo: float, hi: float, lo_inc: bool, hi_inc: bool) -> str:
    def num(v: float) -> str:
        return f"{v:g}"

    if math.isinf(hi):
        return f"number {'>=' if lo_inc else '>'} {num(lo)}"
    return f"{num(lo)} {'<=' if lo_inc else '<'} number {'<=' if hi_inc else '<'} {num(hi)}"


def allowed_text(key: str) -> str:
    """What the parser accepts for ``key``, read from the same tables that :func:`config.validate` checks."""
    f = next(f for f in fields(Config) if f.name == key)
    types = _base_types(f.type)
    optional = type(None) in types
    none_word = "auto" if key in AUTO_KEYS else "none"
    if key in ALLOWED_BY_CODE:
        return ALLOWED_BY_CODE[key]
    if key in CHOICES:
        shown = [_fmt_value(c) for c in CHOICES[key] if c is not None]
        if None in CHOICES[key]:
            shown.append("none")
        return ", ".join(shown[:-1]) + " or " + shown[-1] if len(shown) > 1 else shown[0]
    if key in RANGES:
        text = _number_bound(*RANGES[key])
    elif key in POSITIVE_INTS:
        text = "integer >= 1"
    elif key in NONNEGATIVE_INTS:
        text = "integer >= 0"
    elif bool in types:
        text = "true or false"
    elif int in types:
        text = "integer"
    elif float in types:
        text = "number"
    else:
        text = "text"
    if optional:
        text = text.replace(" or ", ", ") + f" or {none_word}"
    return text


def meaning_text(key: str) -> str:
    """The key's line of meaning, with what its run-time default stands for."""
    entry = KEY_HELP[key]
    text = entry[1]
    if len(entry) > 2:
        text += f" ({entry[2]})"
    return text


def _entry(name: str, default: str, allowed: str, meaning: str) -> list[str]:
    head = f"  {name}={default}"
    body = f"[{allowed}] {meaning}"
    indent = 34
    wrapped = textwrap.wrap(body, WIDTH - indent)
    first = head.ljust(indent) if len(head) < indent - 1 else None
    lines = [first + wrapped[0]] if first is not None else [head, " " * indent + wrapped[0]]
    lines += [" " * indent + w for w in wrapped[1:]]
    return lines


def keys_help(groups: tuple[str, ...] = HELP_GROUPS) -> str:
    """Every configuration key, grouped: ``key=default  [allowed values] meaning``."""
    out: list[str] = []
    for group in groups:
        keys = [k for k, entry in KEY_HELP.items() if entry[0] == group]
        if not keys:
            continue
        out.append(f"{group}:")
        for key in keys:
            out += _entry(key, default_text(key), allowed_text(key), meaning_text(key))
        out.append("")
    return "\n".join(out)


def command_help(command: str) -> str:
    """``tdmpc2 <command> --help``: usage, what the command does, and every key it takes."""
    command = ALIASES.get(command, command)
    usage, _, description = COMMANDS[command]
    out = [f"usage: {usage}", "", *textwrap.wrap(description, WIDTH), ""]
    if command in ("tasks", "buffer"):
        return "\n".join(out)
    if command == "dataset":  # its own keys only, per subcommand
        out.append("keys (key=default [allowed values] meaning):")
        for key, extra in DATASET_KEYS.items():
            out += _entry(key, _fmt_value(extra.default), extra.allowed, extra.meaning)
        return "\n".join(out)
    if command == "embeddings":  # its own keys only (no configuration keys)
        out.append("keys (key=default [allowed values] meaning):")
        for key, extra in EMBEDDINGS_KEYS.items():
            out += _entry(key, _fmt_value(extra.default), extra.allowed, extra.meaning)
        return "\n".join(out)
    out += [*textwrap.wrap("Keys (key=default [allowed values] meaning). Values are typed as on the reference's "
                           "command line: true/false, none, 1e6, 5*1000000.", WIDTH), ""]
    if command == "bench":
        out.append("benchmark:")
        for key, extra in BENCH_KEYS.items():
            out += _entry(key, _fmt_value(extra.default), extra.allowed, extra.meaning)
        out.append("")
    out.append(keys_help())
    out += textwrap.wrap("Set at run time from the environment or the task set (rejected on the command line): "
                         + ", ".join(DERIVED_KEYS) + ".", WIDTH)
    return "\n".join(out)


def main_help() -> str:
    """``tdmpc2 --help``: the commands."""
    out = ["usage: tdmpc2 <command> key=value ...", "", "commands:"]
    for name, (usage, summary, _) in COMMANDS.items():
        out.append(f"  {name:<10} {summary:<52} {usage}")
    out += ["", "`tdmpc2 <command> --help` lists every key of a command with its default, allowed values and "
                "meaning.", "`python -m tdmpc2 ...` is the same program."]
    return "\n".join(out)


def wants_help(args: list[str]) -> bool:
    """Whether a command's arguments ask for help (``-h``, ``--help`` or ``help`` anywhere)."""
    return any(a in HELP_FLAGS for a in args)


__all__ = ["BENCH_KEYS", "COMMANDS", "DATASET_KEYS", "EMBEDDINGS_KEYS", "allowed_text", "command_help",
           "dataset_keys_for", "default_text", "keys_help", "main_help", "meaning_text", "wants_help"]
