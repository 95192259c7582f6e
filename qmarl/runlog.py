"""A run directory's files: config.toml, metrics.csv (whole rows only), checkpoint.pt, curves.png."""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from qmarl.errors import CheckpointError, QmarlError
from qmarl.io import atomic_write_bytes
from qmarl.metrics import FIG4_KEYS, TABLE4_KEYS

__all__ = [
    "METRICS",
    "RunDir",
    "check_checkpoint",
    "checkpoint_updates",
    "load_checkpoint",
    "plot_curves",
]

METRICS = [
    "update",
    "episodes",
    "total_reward",
    *TABLE4_KEYS,
    "actor_loss",
    "critic_loss",
    "entropy",
    "timeouts",
    "robot_contacts",
]
CHECKPOINT_FORMAT = 1


class RunDir:
    """The files of one training run."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.config = self.path / "config.toml"
        self.metrics = self.path / "metrics.csv"
        self.checkpoint = self.path / "checkpoint.pt"
        self.curves = self.path / "curves.png"

    def has_run(self) -> bool:
        return self.config.exists() or self.metrics.exists() or self.checkpoint.exists()

    def prepare(self, resume: bool, force: bool, log: Callable[[str], None] = print) -> bool:
        """Create the folder; refuse to mix two runs unless resuming or forcing.

        Returns whether training continues from the checkpoint. ``resume`` on a run killed
        before its first checkpoint (metrics rows, no checkpoint) starts it again from
        update 0, saying so: the run's seeds make the restart give the same rows.
        """
        if self.path.exists() and not self.path.is_dir():
            raise QmarlError(f"{self.path}: exists and is not a directory")
        if self.has_run() and not (resume or force):
            raise QmarlError(
                f"{self.path}: already holds a run; pass --resume to continue it or --force to replace it"
            )
        if resume and not self.checkpoint.exists():
            log(f"{self.path}: no checkpoint to resume from yet; starting from update 0")
            resume, force = False, True
        self.path.mkdir(parents=True, exist_ok=True)
        if force and not resume:
            for f in (self.metrics, self.checkpoint, self.curves):
                f.unlink(missing_ok=True)
        for f in (self.config, self.metrics, self.checkpoint, self.curves):
            for tmp in self.path.glob(f".{f.name}.*.tmp"):  # a write cut short by a kill
                tmp.unlink(missing_ok=True)
        return resume

    # -- metrics ------------------------------------------------------------------------------
    def start_metrics(self, keep_rows: int) -> None:
        """Keep the header and the first ``keep_rows`` rows (those a checkpoint covers)."""
        rows = self.read_metrics()[:keep_rows] if self.metrics.exists() else []
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=METRICS, lineterminator="\n")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: row.get(k, "") for k in METRICS})
        atomic_write_bytes(self.metrics, buf.getvalue().encode())

    def append_metrics(self, row: dict) -> None:
        """Append one whole row (a single write, flushed and fsynced)."""
        buf = io.StringIO()
        csv.DictWriter(buf, fieldnames=METRICS, lineterminator="\n").writerow(
            {k: _fmt(row[k]) for k in METRICS}
        )
        with open(self.metrics, "a", encoding="utf-8") as fh:
            fh.write(buf.getvalue())
            fh.flush()
            os.fsync(fh.fileno())

    def read_metrics(self) -> list[dict]:
        with open(self.metrics, encoding="utf-8") as fh:
            text = fh.read()
        lines = text.splitlines(keepends=True)
        if lines and not lines[-1].endswith("\n"):
            lines = lines[:-1]  # a row cut by a kill is not a row
        return list(csv.DictReader(io.StringIO("".join(lines))))

    # -- checkpoints ---------------------------------------------------------------------------
    def save_checkpoint(self, state: dict) -> None:
        buf = io.BytesIO()
        torch.save(state | {"format": CHECKPOINT_FORMAT}, buf)
        atomic_write_bytes(self.checkpoint, buf.getvalue())

    def load_checkpoint(self) -> dict:
        return load_checkpoint(self.checkpoint)


def load_checkpoint(path: str | os.PathLike) -> dict:
    """Read a checkpoint, or raise :class:`CheckpointError` naming the file and the problem."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # truncated, not a torch file, ...
        raise CheckpointError(
            f"{path}: unreadable checkpoint ({type(exc).__name__}: {str(exc).splitlines()[0][:120]})"
        ) from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a qmarl checkpoint (format {CHECKPOINT_FORMAT})")
    return state


def _fmt(v):
    if isinstance(v, float):
        return repr(v)
    return v


def check_checkpoint(state: dict, path, scheme: str, sizes: list[int]) -> None:
    """Refuse a checkpoint of another scheme or scenario size, naming what differs."""
    if state.get("scheme") != scheme:
        raise CheckpointError(
            f"{path}: checkpoint of scheme {state.get('scheme')!r}, this run is {scheme!r}"
        )
    if list(state.get("sizes", [])) != list(sizes):
        names = ("agents", "observation size", "state size", "actions")
        got = list(state.get("sizes", []))
        diff = [
            f"{n} {a} vs {b}" for n, a, b in zip(names, got, sizes, strict=False) if a != b
        ] or ["sizes"]
        raise CheckpointError(
            f"{path}: checkpoint is for another scenario size ({', '.join(diff)})"
        )


def checkpoint_updates(state: dict, path="checkpoint") -> int:
    """The updates a checkpoint holds (a one-line error for one that counts another way)."""
    if "update" not in state:
        raise CheckpointError(
            f"{path}: written by an older version (it counts 'episode', not 'update'); "
            "train the run again"
        )
    return int(state["update"])


def plot_curves(rows: list[dict], out, title: str = "") -> None:
    """The paper's Fig. 4 panels for one run: reward and Table IV metrics per update, over the
    training episodes so far."""
    from matplotlib.figure import Figure  # no pyplot: no GUI backend, no global state

    keys = FIG4_KEYS
    fig = Figure(figsize=(12, 8))
    axes = fig.subplots(3, 3)
    ep = [int(r["episodes"]) for r in rows]
    for ax, key in zip(axes.flat, keys, strict=True):
        vals = np.array([float(r[key]) for r in rows])
        ax.plot(ep, vals, lw=0.8, alpha=0.5)
        if len(vals) >= 5:
            w = max(1, len(vals) // 20)
            ax.plot(ep[w - 1 :], np.convolve(vals, np.ones(w) / w, "valid"), lw=1.5)
        ax.set_title(key.replace("_", " "), fontsize=9)
        ax.set_xlabel("training episodes", fontsize=8)
    fig.suptitle(title)
    # fixed margins: tight_layout would draw the whole figure once more just to measure it
    fig.subplots_adjust(left=0.05, right=0.985, bottom=0.06, top=0.93, hspace=0.5, wspace=0.22)
    tmp = f"{out}.tmp.png"
    fig.savefig(tmp, dpi=90)
    os.replace(tmp, out)
