"""Run logging: console table, CSV files (rewritten atomically), progress line with ETA, optional TensorBoard
and Weights & Biases. No library code prints outside this module."""

from __future__ import annotations

import csv
import io
import json
import sys
import time
from pathlib import Path
from typing import Any

from .checkpoint import atomic_write_text

EVAL_FIELDS = ["step", "agent_step", "episode", "episode_reward", "episode_success", "episode_length",
               "elapsed_time", "steps_per_second"]


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}" if abs(v) < 1e4 else f"{v:,.0f}"
    return str(v)


class CSVLog:
    """An append-only CSV file. Rows are appended and flushed one by one; a row cut short by a crash is dropped
    when the file is reopened, and on resume rows after the resumed step are dropped (they will be produced
    again), by one atomic rewrite."""

    def __init__(self, path: Path, fields: list[str] | None = None, key: str = "agent_step") -> None:
        self.path = path
        self.fields = fields
        self.key = key  # the column that orders rows (offline logs: iteration)
        self.rows: list[dict[str, Any]] = []
        if path.is_file():
            with open(path, newline="") as f:
                reader = csv.DictReader(f)
                self.fields = list(reader.fieldnames or []) or self.fields
                self.rows = [r for r in reader if None not in r.values() and None not in r]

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
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.fields, extrasaction="ignore").writerow(row)

    def _rewrite(self) -> None:
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=self.fields or [], extrasaction="ignore")
        writer.writeheader()
        writer.writerows(self.rows)
        atomic_write_text(buf.getvalue(), self.path)


class Logger:
    """Writes ``eval.csv`` (``step`` = environment frames, as in the published results), ``train.csv`` (every
    loss, gradient norm and throughput, once per episode), ``config.json``, and optional TensorBoard/W&B."""

    def __init__(self, cfg, run_dir: Path, total_steps: int, action_repeat: int, resume_step: int | None = None,
                 unit: str = "agent steps"):
        self.cfg = cfg
        self.unit = unit  # what ``step`` counts in progress lines (offline: updates)
        self.run_dir = run_dir
        run_dir.mkdir(parents=True, exist_ok=True)
        self.total_steps = total_steps
        self.action_repeat = action_repeat
        self.eval_log = CSVLog(run_dir / "eval.csv", list(EVAL_FIELDS)) if cfg.save_csv else None
        self.train_log = CSVLog(run_dir / "train.csv") if cfg.save_csv else None
        for log in (self.eval_log, self.train_log):
            if log is not None:
                log.truncate_after(resume_step)  # a fresh run (None) starts empty files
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
                group=f"{cfg.task}-{cfg.exp_name}", tags=[cfg.task, cfg.exp_name, f"seed:{cfg.seed}"],
                config=cfg.to_dict(), resume="allow",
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
        """metrics: agent_step, episode, episode_reward, episode_success, episode_length, elapsed_time."""
        row = {"step": metrics["agent_step"] * self.action_repeat, **metrics}
        row["steps_per_second"] = metrics["agent_step"] / max(metrics["elapsed_time"], 1e-9)
        if self.eval_log is not None:
            self.eval_log.append(row)
        self._external("eval", row, row["step"])
        self._clear_progress()
        cols = [("frames", "step"), ("agent steps", "agent_step"), ("episode", "episode"),
                ("reward", "episode_reward"), ("success", "episode_success"), ("time (s)", "elapsed_time")]
        if not self._header_printed:
            print("eval | " + " | ".join(f"{c:>11}" for c, _ in cols), flush=True)
            self._header_printed = True
        print("eval | " + " | ".join(f"{_fmt(row[k]):>11}" for _, k in cols), flush=True)

    def log_train(self, metrics: dict[str, Any]) -> None:
        row = {"step": metrics["agent_step"] * self.action_repeat, **metrics}
        if self.train_log is not None:
            self.train_log.append(row)
        self._external("train", row, row["step"])

    def info(self, message: str) -> None:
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
        eta = (self.total_steps - step) / rate if rate > 0 else float("inf")
        eta_s = time.strftime("%H:%M:%S", time.gmtime(eta)) if eta < 8.64e5 else "--"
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
