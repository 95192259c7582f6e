"""Hooks into the trainer's loop, for recording, timing and evaluation outside it.

A :class:`Callback` is called by :class:`qmarl.learn.trainer.Trainer` at three moments; the
trainer passes itself, so a hook may read its public state (``cfg``, ``pool``, ``actor``,
``critic``, ``timing``, ``run``). Hooks observe: what they do never changes a run's results
(metrics.csv, checkpoints), which the trainer writes before it calls them.
"""

from __future__ import annotations

__all__ = ["Callback"]


class Callback:
    """Override what you need; every hook does nothing by default."""

    def on_train_start(self, trainer, start: int) -> None:
        """Models built, checkpoint restored (``start`` updates already done), before the loop."""

    def on_update_end(self, trainer, update: int, row: dict) -> None:
        """After update ``update`` (0-based): its metrics ``row`` is written and checkpointed."""

    def on_train_end(self, trainer, rows: list[dict]) -> None:
        """After the last update (or a stop by a signal), every row of the run in ``rows``."""
