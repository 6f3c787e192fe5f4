"""``tdmpc2 embeddings checkpoint=PATH [out=DIR]``: a 2-D t-SNE of a multitask model's learned task embeddings,
coloured by domain and labelled by task, as the figures of the paper (§4 and the appendix "T-SNE of task
embeddings"), with the coordinates also written as CSV (task, domain, x, y).

The embeddings are the rows of the model's task-embedding table (``task_emb.weight``, one row per task id) of our
checkpoints (mt30, mt80 or a set of your own, whose task list the checkpoint records) and of official multitask
checkpoints (``{"model": state_dict}``, converted by :mod:`tdmpc2.convert`; 30 or 80 rows name mt30 or mt80, any
other count needs ``task=``). The table is an ``nn.Embedding(max_norm=1)``: a looked-up row with a norm above 1 is
scaled to norm 1 before the model uses it, so the rows are plotted as the model uses them.

Needs the ``plot`` extra (matplotlib for the figure, scikit-learn for t-SNE).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import tasks as T
from .config import ConfigError, _closest
from .envs import MissingExtraError
from .usage import EMBEDDINGS_KEYS

# Legend names of the registry's domains.
DOMAIN_TITLES: dict[str, str] = {
    "dmcontrol": "DMControl", "metaworld": "Meta-World", "myosuite": "MyoSuite", "maniskill": "ManiSkill",
    "gym": "Gymnasium", "custom": "your envs",
}


@dataclass(frozen=True)
class EmbeddingPlot:
    """What :func:`plot_task_embeddings` drew: the task names and domains in task-id order, their (N, 2) t-SNE
    coordinates, and the files written."""

    tasks: tuple[str, ...]
    domains: tuple[str, ...]
    coords: np.ndarray  # (N, 2)
    csv: Path
    png: Path


def _require(module: str, package: str) -> None:
    import importlib

    try:
        importlib.import_module(module)
    except ImportError as e:
        raise MissingExtraError(f"the task-embedding plot needs the package {package!r}, which is not installed "
                                f"({e}). Install it with: pip install 'tdmpc2[plot]'") from e


def task_embeddings(ckpt: dict, path: str | Path, task: str | None = None) -> tuple[tuple[str, ...], np.ndarray]:
    """The task names (id order) and the (N, task_dim) task embeddings of a loaded checkpoint, as the model uses
    them (rows scaled to norm <= 1). ConfigError for a single-task checkpoint, one with a single task embedding (a
    finetuned model), or task names that do not match the table (``task``: the set, for official checkpoints)."""
    state = ckpt["agent"]["model"]
    if "task_emb.weight" not in state:
        raise ConfigError(f"checkpoint {path} is a single-task model: it has no task embeddings to plot (a multitask "
                          "model, trained on mt30, mt80 or a set:..., has one per task)")
    table = state["task_emb.weight"].detach().float().cpu().numpy()
    rows = table.shape[0]
    if rows < 2:
        raise ConfigError(f"checkpoint {path} has {rows} task embedding (a model finetuned on one task): a t-SNE "
                          "plot needs a multitask model with at least 2 tasks")
    given = T.set_tasks(task) if task is not None else None
    recorded = (ckpt.get("env_spec") or {}).get("tasks")
    if recorded:
        names = tuple(recorded)
        if given is not None and given != names:
            raise ConfigError(f"task={T.set_label(task or '')} is not the set checkpoint {path} was trained on: "
                              + T.describe_set_difference(names, given, new_label="task="))
    elif given is not None:
        names = given
    else:
        by_count = {len(v): k for k, v in T.TASK_SETS.items()}
        if rows not in by_count:
            raise ConfigError(f"checkpoint {path} has {rows} task embeddings and records no task names: give "
                              "task=<the set it was trained on> (mt30, mt80, set:<task>,<task>,... in id order)")
        names = T.TASK_SETS[by_count[rows]]
    if len(names) != rows:
        raise ConfigError(f"checkpoint {path} has {rows} task embeddings, but {len(names)} task names "
                          f"({T.set_label(task) if task else 'recorded'})")
    # nn.Embedding(max_norm=1) renormalises a row to norm 1 when it is looked up with a larger norm
    norms = np.linalg.norm(table, axis=1, keepdims=True)
    return names, table / np.maximum(norms, 1.0)


def tsne_2d(embeddings: np.ndarray, perplexity: float = 30.0, seed: int = 0) -> np.ndarray:
    """(N, D) -> (N, 2) t-SNE coordinates with a fixed ``random_state``. The perplexity is clipped to (N - 1) / 3
    (at least 1): t-SNE needs it below the number of points, and it weighs about 3 x perplexity neighbours of each
    point, so with a larger one every point of a small set (a set of your own may have a few tasks) is every
    other's neighbour and clusters vanish."""
    _require("sklearn", "scikit-learn")
    from sklearn.manifold import TSNE

    n = embeddings.shape[0]
    tsne = TSNE(n_components=2, perplexity=min(float(perplexity), max(1.0, (n - 1) / 3)), random_state=seed,
                init="pca", learning_rate="auto")
    return np.asarray(tsne.fit_transform(embeddings.astype(np.float64)), dtype=np.float64)


def _domain(task: str) -> str:
    from .envs import UnknownTaskError

    try:
        return T.task_domain(task)
    except UnknownTaskError:  # e.g. an env registered in the process that trained the model, not in this one
        return "other"


def _draw(tasks: tuple[str, ...], domains: tuple[str, ...], xy: np.ndarray, title: str, path: Path) -> None:
    _require("matplotlib", "matplotlib")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 7))
    FigureCanvasAgg(fig)  # no pyplot: works without a display and leaves the global backend alone
    ax = fig.add_subplot()
    colours = ("#1b9e9e", "#d6404e", "#6a51a3", "#e6912e", "#3f7f3f", "#7f7f7f", "#b05fa0")
    for k, domain in enumerate(dict.fromkeys(domains)):  # domains in order of first appearance
        idx = [i for i, d in enumerate(domains) if d == domain]
        ax.scatter(xy[idx, 0], xy[idx, 1], s=36, color=colours[k % len(colours)],
                   label=DOMAIN_TITLES.get(domain, domain), edgecolors="white", linewidths=0.5)
    for i, name in enumerate(tasks):
        ax.annotate(name, (xy[i, 0], xy[i, 1]), xytext=(3, 3), textcoords="offset points", fontsize=6)
    ax.set_xticks([])
    ax.set_yticks([])  # t-SNE axes have no units
    ax.set_title(title, fontsize=10)
    ax.legend(loc="best", fontsize=8, frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=150)


def plot_task_embeddings(checkpoint: str | Path, out: str | Path | None = None, task: str | None = None,
                         perplexity: float = 30.0, seed: int = 0) -> EmbeddingPlot:
    """Write ``<out>/<checkpoint name>-task-embeddings.png`` (the t-SNE plot) and ``.csv`` (task, domain, x, y in
    task-id order) for a multitask checkpoint; ``out`` defaults to the checkpoint's folder."""
    from . import checkpoint as ckpt_io

    checkpoint = Path(checkpoint)
    if perplexity <= 0:
        raise ConfigError(f"perplexity={perplexity} must be > 0")
    ckpt = ckpt_io.load_file(checkpoint)
    names, emb = task_embeddings(ckpt, checkpoint, task)
    xy = tsne_2d(emb, perplexity, seed)
    domains = tuple(_domain(t) for t in names)
    folder = Path(out) if out is not None else checkpoint.parent
    folder.mkdir(parents=True, exist_ok=True)
    stem = f"{checkpoint.stem}-task-embeddings"
    csv_path, png_path = folder / f"{stem}.csv", folder / f"{stem}.png"
    with open(csv_path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["task", "domain", "x", "y"])
        for name, domain, (x, y) in zip(names, domains, xy, strict=True):
            writer.writerow([name, domain, f"{x:.6f}", f"{y:.6f}"])
    saved = (ckpt.get("config") or {}).get("task")
    source = T.set_label(saved) if isinstance(saved, str) and T.is_task_set(saved) else f"{len(names)} tasks"
    _draw(names, domains, xy, f"t-SNE of the task embeddings of {checkpoint.name} ({source})", png_path)
    return EmbeddingPlot(names, domains, xy, csv_path, png_path)


def _parse(args: list[str]) -> dict[str, str]:
    values: dict[str, str] = {}
    for arg in args:
        arg = arg.removeprefix("--")
        if "=" not in arg:
            raise ConfigError(f"expected key=value, got {arg!r}")
        key, value = arg.split("=", 1)
        if key not in EMBEDDINGS_KEYS:
            raise ConfigError(f"embeddings takes {', '.join(EMBEDDINGS_KEYS)}; unknown key {key!r}."
                              f"{_closest(key, list(EMBEDDINGS_KEYS))}")
        values[key] = value.strip()
    return values


def main(args: list[str]) -> int:
    """``tdmpc2 embeddings checkpoint=PATH [out=DIR] [task=SET] [perplexity=30] [seed=0]``: writes the plot and the
    CSV and prints their paths."""
    values = _parse(args)
    if not values.get("checkpoint"):
        raise ConfigError("embeddings needs checkpoint=PATH (a multitask checkpoint)")
    none = {"", "none", "null"}
    out = values.get("out")
    task = values.get("task")
    try:
        perplexity = float(values.get("perplexity", str(EMBEDDINGS_KEYS["perplexity"].default)))
        seed = int(values.get("seed", str(EMBEDDINGS_KEYS["seed"].default)))
    except ValueError as e:
        raise ConfigError(f"embeddings: perplexity must be a number and seed an integer ({e})") from None
    if seed < 0:
        raise ConfigError(f"seed={seed} must be >= 0")
    if task is not None and task.lower() not in none:
        try:
            task = T.canonical_set_name(task)
        except T.TaskSetError as e:
            raise ConfigError(f"task={task}: {e}") from None
    else:
        task = None
    result = plot_task_embeddings(values["checkpoint"], None if out is None or out.lower() in none else out,
                                  task=task, perplexity=perplexity, seed=seed)
    print(f"{len(result.tasks)} task embeddings ({', '.join(sorted(set(result.domains)))})")
    print("plot:", result.png)
    print("coordinates:", result.csv)
    return 0


__all__ = ["EmbeddingPlot", "main", "plot_task_embeddings", "task_embeddings", "tsne_2d"]
