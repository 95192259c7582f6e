"""The trainer's hooks: called at the moments they name, with the trainer's state, and never
changing what a run writes."""

import functools

from qmarl.config import TrainConfig
from qmarl.learn.callbacks import Callback
from qmarl.learn.losses import ActorLoss, CriticLoss
from qmarl.learn.trainer import Trainer
from qmarl.run.toy_env import TargetGame


class Recorder(Callback):
    def __init__(self):
        self.calls = []

    def on_train_start(self, trainer, start):
        self.calls.append(("start", start, trainer.actor is not None))

    def on_update_end(self, trainer, update, row):
        self.calls.append(
            ("update", update, row["episodes"], {"actor", "env", "update"} <= set(trainer.timing))
        )

    def on_train_end(self, trainer, rows):
        self.calls.append(("end", len(rows)))


def test_hooks_see_every_update_and_change_nothing(tmp_path):
    env_fn = functools.partial(TargetGame, n_agents=2, horizon=4)
    quiet = {"log": lambda *a: None, "progress": False}
    cfg = TrainConfig(scheme="comp2", updates=3, envs=2, seed=2)
    plain = Trainer(cfg, env_fn, out=tmp_path / "plain", **quiet)
    plain.train()
    recorder = Recorder()
    hooked = Trainer(cfg, env_fn, out=tmp_path / "hooked", callbacks=[recorder], **quiet)
    hooked.train()
    timing = True  # (the trainer's split of its time is there to read)
    assert recorder.calls == [
        ("start", 0, True),
        ("update", 0, 2, timing),
        ("update", 1, 4, timing),
        ("update", 2, 6, timing),
        ("end", 3),
    ]
    assert (tmp_path / "hooked/metrics.csv").read_bytes() == (
        tmp_path / "plain/metrics.csv"
    ).read_bytes()
    assert isinstance(hooked.actor_loss, ActorLoss) and isinstance(hooked.critic_loss, CriticLoss)
