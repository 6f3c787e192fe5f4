"""Run logging: console table, CSV files (rewritten atomically), progress line with ETA, optional TensorBoard
and Weights & Biases. No library code prints outside this module."""

from __future__ import annotations

import csv
import io
import json
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .checkpoint import atomic_write_text
from .tasks import is_custom_set, set_slug

if TYPE_CHECKING:
    from .config import Config

EVAL_FIELDS = ["step", "agent_step", "episode", "episode_reward", "episode_success", "episode_length",
               "elapsed_time", "steps_per_second", "episode_reward_min", "episode_reward_max"]


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}" if abs(v) < 1e4 else f"{v:,.0f}"
    return str(v)


def _fmt_duration(seconds: float) -> str:
    """HH:MM:SS, or -- when unknown (no rate yet) or beyond ten days."""
    return time.strftime("%H:%M:%S", time.gmtime(seconds)) if 0 <= seconds < 8.64e5 else "--"


_NOTED: set[str] = set()


def note_once(key: str, message: str) -> None:
    """Print ``message`` to stderr the first time ``key`` is noted in this process (e.g. the first compile)."""
    if key in _NOTED:
        return
    _NOTED.add(key)
    print(message, file=sys.stderr, flush=True)


class CountProgress:
    """Progress over a known number of items that each take a while (evaluation episodes, dataset chunks): one line
    per finished item on stderr, with the elapsed time and an ETA from the mean time per item so far.

    ``tdmpc2 evaluate`` prints ``eval episode 3/10 | return 812.3 | 41 s | ETA 00:04:48``; nothing when
    ``enabled`` is false (``progress=false``).
    """

    def __init__(self, total: int, what: str, enabled: bool = True) -> None:
        self.total, self.what, self.enabled = total, what, enabled
        self._t0 = time.time()

    def update(self, done: int, detail: str = "") -> str:
        """Report that ``done`` of ``total`` items are finished; returns the line (printed when enabled)."""
        elapsed = time.time() - self._t0
        eta = elapsed / done * (self.total - done) if done > 0 else -1.0
        line = f"{self.what} {done}/{self.total}" + (f" | {detail}" if detail else "") + \
            f" | {elapsed:.0f} s | ETA {_fmt_duration(eta)}"
        if self.enabled:
            if sys.stderr.isatty():
                sys.stderr.write("\r\033[K")
            print(line, file=sys.stderr, flush=True)
        return line


class CSVLog:
    """An append-only CSV file. Rows are appended and flushed one by one; a row cut short by a crash is dropped
    when the file is reopened, and on resume rows after the resumed step are dropped (they will be produced
    again), by one atomic rewrite. The rows are also kept in memory: a file that changed since this log last
    wrote it (replaced by a ``git checkout`` or ``git stash`` of a committed run folder, truncated, removed) is
    written again whole instead of appended to, so no row is lost."""

    def __init__(self, path: Path, fields: list[str] | None = None, key: str = "agent_step") -> None:
        self.path = path
        self.fields = fields
        self.key = key  # the column that orders rows (offline logs: iteration)
        self.rows: list[dict[str, Any]] = []
        self._stamp: tuple[int, int] | None = None  # (inode, size) of the file as this log last left it
        if path.is_file():
            with open(path, newline="") as f:
                reader = csv.DictReader(f)
                self.fields = list(reader.fieldnames or []) or self.fields
                self.rows = [r for r in reader if None not in r.values() and None not in r]
            self._stamp = self._stat()

    def _stat(self) -> tuple[int, int] | None:
        try:
            st = os.stat(self.path)
        except FileNotFoundError:
            return None
        return st.st_ino, st.st_size

    def truncate_after(self, step: int | None) -> None:
        """Keep rows whose ``key`` column is at most ``step`` (None: drop all) and rewrite the file atomically."""
        self.rows = [] if step is None else [r for r in self.rows if int(float(r[self.key])) <= step]
        self._rewrite()

    def append(self, row: dict[str, Any]) -> None:
        new_keys = [k for k in row if self.fields is None or k not in self.fields]
        if self.fields is None or new_keys:
            self.fields = (self.fields or []) + new_keys
            self.rows.append(row)
            self._rewrite()  # header changed: rewrite once
            return
        self.rows.append(row)
        if self._stamp is None or self._stat() != self._stamp:
            self._rewrite()  # not the file this log wrote (see the class docstring)
            return
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.fields, extrasaction="ignore").writerow(row)
        self._stamp = self._stat()

    def _rewrite(self) -> None:
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=self.fields or [], extrasaction="ignore")
        writer.writeheader()
        writer.writerows(self.rows)
        atomic_write_text(buf.getvalue(), self.path)
        self._stamp = self._stat()


def wandb_names(cfg: Config) -> dict[str, Any]:
    """W&B ``group`` and ``tags`` of a run: ``<task>-<exp_name>`` and [task, exp_name, seed:<seed>], as the
    reference names them. A task set of your own is named by its short folder name (``set-a+b``, or
    ``set-<N>tasks-<hash>`` for long lists; the full list is in the run's config): W&B refuses tags over 64
    characters and groups over 128, which a listed set passes quickly."""
    task = set_slug(cfg.task) if is_custom_set(cfg.task) else cfg.task
    return {"group": f"{task}-{cfg.exp_name}"[:128],
            "tags": [t[:64] for t in (task, cfg.exp_name, f"seed:{cfg.seed}")]}


class Logger:
    """Writes ``eval.csv`` (``step`` = environment frames, as in the published results), ``train.csv`` (every
    loss, gradient norm and throughput, once per episode), ``config.json``, and optional TensorBoard/W&B.

    ``rank`` > 0 (the other processes of a data-parallel run, :mod:`tdmpc2.distributed`): writes only its own
    ``train.csv`` (its episodes and its batches' losses) into ``run_dir`` (the trainer gives it the rank's folder),
    shows no progress, and prints only warnings, prefixed ``rank <r>:``; rank 0 logs for the run."""

    def __init__(self, cfg: Config, run_dir: Path, total_steps: int, action_repeat: int,
                 resume_step: int | None = None, unit: str = "agent steps", has_success: bool = True,
                 rank: int = 0, eval_resume_step: int | None = None) -> None:
        self.rank = rank
        if rank != 0:
            cfg = cfg.replace(tensorboard=False, enable_wandb=False, progress=False)
        self.cfg = cfg
        # Whether the domain reports success (Meta-World, MyoSuite, ManiSkill): only then does the console table
        # have a success column (eval.csv keeps its columns either way).
        self.has_success = has_success
        self.unit = unit  # what ``step`` counts in progress lines (offline: updates)
        self.run_dir = run_dir
        run_dir.mkdir(parents=True, exist_ok=True)
        self.total_steps = total_steps
        self.action_repeat = action_repeat
        self.eval_log = CSVLog(run_dir / "eval.csv", list(EVAL_FIELDS)) if cfg.save_csv and rank == 0 else None
        self.train_log = CSVLog(run_dir / "train.csv") if cfg.save_csv else None
        # A fresh run (None) starts empty files; a resumed one drops the rows a killed process wrote after the
        # checkpoint. The evaluation rows kept are those the checkpoint records (``eval_resume_step``: its last
        # evaluated step): an evaluation at the checkpoint's own step runs after the checkpoint (a stop there
        # checkpoints first), so a row at that step may be from a lost process and is written again.
        if self.eval_log is not None:
            self.eval_log.truncate_after(resume_step if eval_resume_step is None else eval_resume_step)
        if self.train_log is not None:
            self.train_log.truncate_after(resume_step)
        if rank == 0:
            atomic_write_text(json.dumps(cfg.to_dict(), indent=2, default=str) + "\n", run_dir / "config.json")
        self._tb = None
        if cfg.tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError as e:
                raise ImportError("tensorboard=true needs TensorBoard: pip install 'tdmpc2[log]'") from e
            self._tb = SummaryWriter(str(run_dir / "tb"))
        self._wandb = None
        if cfg.enable_wandb and cfg.wandb_project not in (None, "none"):
            try:
                import os

                import wandb
            except ImportError as e:
                raise ImportError("wandb logging needs wandb: pip install 'tdmpc2[log]'") from e
            if cfg.wandb_silent:
                os.environ["WANDB_SILENT"] = "true"
            self._wandb = wandb.init(
                project=cfg.wandb_project, entity=cfg.wandb_entity, name=str(cfg.seed), dir=str(run_dir),
                config=cfg.to_dict(), resume="allow", **wandb_names(cfg),
            )
        self._start = time.time()
        self._last_progress = 0.0
        self._progress_start_step: int | None = None
        self._header_printed = False

    # -- sinks -------------------------------------------------------------------------------------------------
    def _external(self, category: str, metrics: dict[str, Any], step: int) -> None:
        if self._tb is not None:
            for k, v in metrics.items():
                if isinstance(v, int | float):
                    self._tb.add_scalar(f"{category}/{k}", v, step)
        if self._wandb is not None:
            self._wandb.log({f"{category}/{k}": v for k, v in metrics.items()}, step=step)

    def log(self, category: str, metrics: dict[str, Any], step: int) -> None:
        """Send metrics to TensorBoard / W&B only (the offline trainer writes its own CSVs)."""
        self._external(category, metrics, step)

    def log_eval(self, metrics: dict[str, Any]) -> None:
        """metrics: agent_step, episode, episode_reward (+ _min, _max over the episodes), episode_success,
        episode_length, elapsed_time."""
        row = {"step": metrics["agent_step"] * self.action_repeat, **metrics}
        row["steps_per_second"] = metrics["agent_step"] / max(metrics["elapsed_time"], 1e-9)
        if self.eval_log is not None:
            self.eval_log.append(row)
        self._external("eval", row, row["step"])
        self._clear_progress()
        cols = [("frames", "step"), ("agent steps", "agent_step"), ("episode", "episode"),
                ("reward", "episode_reward"), ("success", "episode_success"), ("time (s)", "elapsed_time")]
        if not self.has_success:
            cols.remove(("success", "episode_success"))
        if not self._header_printed:
            print("eval | " + " | ".join(f"{c:>11}" for c, _ in cols), flush=True)
            self._header_printed = True
        print("eval | " + " | ".join(f"{_fmt(row[k]):>11}" for _, k in cols), flush=True)

    def log_video(self, frames: list, path: Path, step: int, fps: int = 15, tag: str = "eval/video") -> None:
        """An evaluation video, already written to ``path`` (mp4), also to TensorBoard and W&B when enabled.

        TensorBoard gets an animated GIF in its Images tab (what ``SummaryWriter.add_video`` writes, encoded here
        with imageio rather than moviepy), at half the resolution and at most 250 frames to keep event files
        small; W&B gets the mp4 file itself. ``step`` is in the unit of the other metrics (frames; offline:
        iterations).
        """
        if self._tb is not None and frames:
            import imageio.v2 as imageio
            import numpy as np
            import numpy.typing as npt
            from tensorboard.compat.proto.summary_pb2 import Summary

            stride = max(1, -(-len(frames) // 250))
            small: list[npt.ArrayLike] = [np.ascontiguousarray(np.asarray(f)[::2, ::2, :3]) for f in frames[::stride]]
            h, w = np.shape(small[0])[:2]
            buf = io.BytesIO()
            imageio.mimsave(buf, small, format="GIF", duration=1000 * stride / fps, loop=0)
            image = Summary.Image(height=h, width=w, colorspace=3, encoded_image_string=buf.getvalue())
            self._tb._get_file_writer().add_summary(Summary(value=[Summary.Value(tag=tag, image=image)]), step)
        if self._wandb is not None:
            import wandb

            self._wandb.log({tag: wandb.Video(str(path), fps=fps, format="mp4")}, step=step)

    def log_train(self, metrics: dict[str, Any]) -> None:
        row = {"step": metrics["agent_step"] * self.action_repeat, **metrics}
        if self.train_log is not None:
            self.train_log.append(row)
        self._external("train", row, row["step"])

    def info(self, message: str) -> None:
        if self.rank != 0:
            if message.lstrip().startswith("warning"):
                print(f"rank {self.rank}: {message.strip()}", flush=True)
            return
        self._clear_progress()
        print(message, flush=True)

    # -- progress ----------------------------------------------------------------------------------------------
    def _clear_progress(self) -> None:
        if sys.stderr.isatty():
            sys.stderr.write("\r\033[K")

    def progress(self, step: int, extra: str = "") -> None:
        """Progress with agent steps/s and ETA: in place on a terminal, else a line every 60 s."""
        if not self.cfg.progress:
            return
        now = time.time()
        tty = sys.stderr.isatty()
        if now - self._last_progress < (0.5 if tty else 60.0):
            return
        if self._progress_start_step is None:
            self._progress_start_step, self._progress_t0 = step, now
            self._last_progress = now
            return
        self._last_progress = now
        rate = (step - self._progress_start_step) / max(now - self._progress_t0, 1e-9)
        eta_s = _fmt_duration((self.total_steps - step) / rate if rate > 0 else -1.0)
        pct = 100.0 * step / max(self.total_steps, 1)
        line = f"step {step:,}/{self.total_steps:,} ({pct:.1f}%) | {rate:.2f} {self.unit}/s | ETA {eta_s} {extra}"
        if tty:
            sys.stderr.write("\r\033[K" + line)
            sys.stderr.flush()
        else:
            print(line, file=sys.stderr, flush=True)

    def close(self) -> None:
        self._clear_progress()
        if self._tb is not None:
            self._tb.close()
        if self._wandb is not None:
            self._wandb.finish()
