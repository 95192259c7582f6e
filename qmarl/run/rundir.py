"""A run directory's files: config.toml, metrics.csv (whole rows only), checkpoint.pt, curves.png."""

from __future__ import annotations

import csv
import io
import os
import pickle
from collections.abc import Callable
from dataclasses import fields
from pathlib import Path

import numpy as np
import torch

from qmarl.config import TrainConfig
from qmarl.errors import CheckpointError, QmarlError
from qmarl.io import atomic_write_bytes, write_errors
from qmarl.metrics import FIG4_KEYS, TABLE4_KEYS
from qmarl.models.schemes import get_scheme

__all__ = [
    "METRICS",
    "RunDir",
    "check_checkpoint",
    "checkpoint_updates",
    "check_entries",
    "load_checkpoint",
    "plot_curves",
    "resume_config",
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
        with write_errors(self.metrics), open(self.metrics, "a", encoding="utf-8") as fh:
            fh.write(buf.getvalue())  # (a row cut short by a full disk is no row: read_metrics)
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
    """Read a checkpoint, or raise :class:`CheckpointError` naming the file and the problem.

    A checkpoint is data: it loads with ``torch.load(weights_only=True)`` (tensors and plain
    values only), so a file whose pickle would construct any other object -- an older format
    or a crafted file -- is refused without running anything; every entry is checked
    (:func:`check_entries`)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        if "weights only load failed" not in str(exc).lower():
            raise CheckpointError(f"{path}: unreadable checkpoint ({_first_line(exc)})") from None
        raise CheckpointError(
            f"{path}: refused: it holds Python objects other than tensors and plain values "
            "(an older version's or a crafted file); it was not unpickled"
        ) from None
    except Exception as exc:  # truncated, not a torch file, ...
        raise CheckpointError(f"{path}: unreadable checkpoint ({_first_line(exc)})") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a qmarl checkpoint (format {CHECKPOINT_FORMAT})")
    check_entries(state, path)
    return state


def _first_line(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {(str(exc).splitlines() or [''])[0][:120]}"


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_weights(v) -> bool:
    """A module's state dict: names to tensors."""
    return isinstance(v, dict) and all(
        isinstance(k, str) and isinstance(t, torch.Tensor) for k, t in v.items()
    )


def _is_optimizer(v) -> bool:
    return isinstance(v, dict) and isinstance(v.get("state"), dict) and "param_groups" in v


# what :meth:`qmarl.learn.trainer.Trainer._save` writes: entry -> (check, what it must be)
ENTRIES = {
    "scheme": (lambda v: isinstance(v, str), "a scheme name"),
    "config": (lambda v: isinstance(v, dict), "a table of the run's configuration"),
    "update": (lambda v: _is_int(v) and v >= 0, "a count of updates"),
    "sizes": (
        lambda v: isinstance(v, list | tuple) and len(v) == 4 and all(_is_int(x) for x in v),
        "[agents, observation size, state size, actions]",
    ),
    "actor": (_is_weights, "the actor's weights"),
    "critic": (lambda v: v is None or _is_weights(v), "the critic's weights"),
    "target": (lambda v: v is None or _is_weights(v), "the target critic's weights"),
    "opt_actor": (lambda v: v is None or _is_optimizer(v), "the actor's optimiser state"),
    "opt_critic": (lambda v: v is None or _is_optimizer(v), "the critic's optimiser state"),
    "generator": (
        lambda v: isinstance(v, torch.Tensor) and v.dtype == torch.uint8,
        "a torch.Generator state",
    ),
}


def check_entries(state: dict, path) -> None:
    """Refuse a checkpoint with an entry missing or of the wrong kind, in one line naming it."""
    if "update" not in state and "episode" in state:
        raise CheckpointError(
            f"{path}: written by an older version (it counts 'episode', not 'update'); "
            "train the run again"
        )
    for key, (ok, what) in ENTRIES.items():
        if key not in state:
            raise CheckpointError(f"{path}: entry '{key}' is missing")
        if not ok(state[key]):
            raise CheckpointError(
                f"{path}: entry '{key}' must be {what}, got {type(state[key]).__name__}"
            )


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
    """The updates a checkpoint holds (:func:`load_checkpoint` checked the entry)."""
    check_entries(state, path)
    return int(state["update"])


# how a run is computed, not what it computes: these may differ when a run is resumed
RESUME_MAY_CHANGE = (
    "workers",
    "backend",
    "ray_address",
    "worker_timeout",
    "checkpoint_every",
    "teacher_demos",
    "teacher_workers",
)


def resume_config(cfg: TrainConfig, state: dict, path) -> dict:
    """Refuse to resume the checkpoint ``state`` with a config other than its own, in one line
    naming the first key that differs; returns the values to pin in ``cfg`` so that the run
    stays the one its config.toml describes.

    Only how the run is computed (:data:`RESUME_MAY_CHANGE`) and ``updates`` may change:
    ``updates`` to no fewer than the checkpoint holds, and not under ``lr_decay`` (the schedule
    of the updates done depends on it). When the teacher's episodes were the default share of
    the training episodes, they stay the number the run was cloned on (pinned)."""
    old = TrainConfig.from_dict(state["config"], str(path))
    done = int(state["update"])

    def refuse(key, why):
        raise CheckpointError(
            f"{path}: key '{key}' {why}; a resumed run keeps its configuration (train into "
            "another --out, or --force to start this one again)"
        )

    for key, mine, theirs in _differences(cfg, old):
        if key == "train.updates":
            if mine < done:
                refuse(key, f"is {mine} here, fewer than the {done} updates the checkpoint holds")
            if cfg.lr_decay:
                why = "with lr_decay on, it sets the learning rate of the updates done"
                refuse(key, f"is {mine} here, {theirs} in the checkpoint: {why}")
            continue
        here = "here (config.toml or the command line)"
        refuse(key, f"is {mine!r} {here}, {theirs!r} in the checkpoint")
    pin = {}
    if cfg.teacher != "none" and cfg.demonstration_episodes != old.demonstration_episodes:
        pin["teacher_episodes"] = old.demonstration_episodes
    return pin


def _differences(new: TrainConfig, old: TrainConfig):
    """``(key, new value, old value)`` of each setting that decides what a run computes."""
    for f in fields(TrainConfig):
        if f.name in ("env", "model") or f.name in RESUME_MAY_CHANGE:
            continue
        a, b = getattr(new, f.name), getattr(old, f.name)
        if _plain(a) != _plain(b):
            yield f"train.{f.name}", a, b
    env_a = {k: v for k, v in new.env.items() if k != "physics_cache"}
    env_b = {k: v for k, v in old.env.items() if k != "physics_cache"}
    for k in sorted(set(env_a) | set(env_b)):
        if _plain(env_a.get(k)) != _plain(env_b.get(k)):
            yield f"env.{k}", env_a.get(k), env_b.get(k)
    schemes = [new.scheme] + (["planner"] if new.teacher != "none" else [])
    for scheme in schemes:
        opts_a = new.model_options() if scheme == new.scheme else _options(new, scheme)
        opts_b = old.model_options() if scheme == old.scheme else _options(old, scheme)
        for k in sorted(set(opts_a) | set(opts_b)):
            if _plain(opts_a.get(k)) != _plain(opts_b.get(k)):
                yield f"model.{scheme}.{k}", opts_a.get(k), opts_b.get(k)


def _options(cfg: TrainConfig, scheme: str) -> dict:
    return get_scheme(scheme).resolve(cfg.model.get(scheme, {}))


def _plain(v):
    """``v`` with tuples as lists (a TOML file and a checkpoint hold the same value)."""
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return v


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
    png = io.BytesIO()
    fig.savefig(png, format="png", dpi=90)
    atomic_write_bytes(out, png.getvalue())
