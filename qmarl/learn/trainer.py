"""The CTDE quantum multi-agent actor-critic: the paper's Algorithm 1, top to bottom.

For each update: collect one episode from every one of K environments in lockstep (one batched
actor forward per round for all agents of all environments, actions sampled); then for every
time step the TD error ``y_t = r_t + gamma V_target(s_{t+1}) - V(s_t)`` (eq. for y_t; 0 bootstrap
at the episode's end), actor loss ``-sum_t sum_n y_t log pi(a_t^n | z_t^n)`` (y detached, the
paper's MAPG eq. for L_actor), critic loss ``sum_t y_t^2`` (eq. for L_critic), one Adam step each;
the target critic is copied every ``target_update`` updates. Quantum circuits get their
gradients by autograd or, with ``grad = "parameter_shift"``, by the parameter-shift rule.
Episodes are played by :func:`qmarl.run.rollout.rollout`; the TD and GAE estimators live in
:mod:`qmarl.learn.advantage`, the run directory's files (metrics.csv, checkpoints, curves) in
:mod:`qmarl.run.rundir`.
"""

from __future__ import annotations

import signal
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from qmarl.config import TrainConfig, dump_toml
from qmarl.errors import CheckpointError, QmarlError
from qmarl.io import atomic_write_text
from qmarl.learn.advantage import gae, td_errors
from qmarl.learn.callbacks import Callback
from qmarl.learn.cloning import pretrain as pretrain_on_teacher
from qmarl.learn.dagger import DAgger
from qmarl.learn.losses import ActorLoss, CriticLoss
from qmarl.learn.teacher import demonstrations
from qmarl.metrics import TABLE4_KEYS
from qmarl.models.codec import FactoryLayout
from qmarl.models.nets import count_parameters
from qmarl.run.build import build_models
from qmarl.run.envpool import EnvPool
from qmarl.run.rollout import Policy, Round, rollout
from qmarl.run.rundir import (
    RunDir,
    check_checkpoint,
    checkpoint_updates,
    plot_curves,
    resume_config,
)

__all__ = ["Policy", "Trainer", "build_models", "gae", "td_errors"]  # (re-exported)

PHASES = ("teacher", "cloning", "env", "actor", "update")  # the phases ``Trainer.timing`` times


class Trainer:
    """Trains one scheme on environments from ``env_fn`` and keeps a run directory."""

    def __init__(
        self,
        cfg: TrainConfig,
        env_fn: Callable,
        out: str | Path | None = None,
        log: Callable = print,
        progress: bool = True,
        callbacks: Sequence[Callback] = (),
    ):
        self.cfg, self.env_fn, self.log, self.progress = cfg, env_fn, log, progress
        self.callbacks = list(callbacks)  # (qmarl.learn.callbacks)
        self.run = RunDir(out) if out is not None else None
        self._stop_signal: str | None = None
        self.stopped_by: str | None = None  # the signal that ended training early, if any
        # what a run trains and draws with, made by _start() once the environments' sizes are known
        self.pool: EnvPool | None = None  # the environments of the latest train()
        self.actor = self.critic = self.target = None  # critic and target: None without a critic
        self.opt_actor = self.opt_critic = None  # Adam; None for a model without parameters
        self.gen: torch.Generator | None = None  # actions, the teacher's minibatches; checkpointed
        self.policy: Policy | None = None  # the actor's sampler, drawing from ``gen``
        self.layout: FactoryLayout | None = None  # the action codec, with ``credit = "factors"``
        self.demos: tuple[torch.Tensor, torch.Tensor] | None = None  # the teacher's obs, actions
        self.critic_loss: CriticLoss | None = None
        self.actor_loss: ActorLoss | None = None
        # seconds by phase (how, never what: printed and logged, never in metrics.csv)
        self.timing = dict.fromkeys(PHASES, 0.0)
        self.dagger: DAgger | None = None  # (teacher_dagger: qmarl.learn.dagger)
        self._dagger_state: dict | None = None  # DAgger's labels in the checkpoint resumed from

    # -- the loop --------------------------------------------------------------------------
    def train(self, resume: bool = False, force: bool = False) -> list[dict]:
        """Train to ``cfg.updates`` updates (from the run directory's checkpoint with ``resume``;
        over an existing run with ``force``); every update's metrics row, the resumed ones too."""
        cfg = self.cfg
        with EnvPool(
            self.env_fn,
            cfg.envs,
            cfg.workers,
            cfg.backend,
            cfg.ray_address,
            worker_timeout=cfg.worker_timeout,
        ) as pool:
            start, rows = self._start(pool, resume, force)
            board = _tensorboard(self.run)
            handlers = self._install_signal_handlers()
            for cb in self.callbacks:
                cb.on_train_start(self, start)
            bar = _progress(range(start, cfg.updates), cfg.updates, start, self.progress)
            try:
                for update in bar:
                    batch, infos = self._collect(update)
                    t0 = time.perf_counter()
                    losses = self._update(batch, update)
                    self.timing["update"] += time.perf_counter() - t0
                    if self.dagger is not None:  # (before the checkpoint: it keeps the labels)
                        t0 = time.perf_counter()
                        if self.dagger.after_update(self, update):
                            self.timing["teacher"] += time.perf_counter() - t0
                    if self.target is not None and (update + 1) % cfg.target_update == 0:
                        self.target.load_state_dict(self.critic.state_dict())
                    row = _row(update, cfg.envs, batch, infos, losses)
                    rows.append(row)
                    self._record(row, board, update)
                    for cb in self.callbacks:
                        cb.on_update_end(self, update, row)
                    if hasattr(bar, "set_postfix"):
                        bar.set_postfix(reward=f"{row['total_reward']:.1f}")
                    if self._stop_signal:
                        self._stopped(update)
                        break
            finally:
                self._restore_signal_handlers(handlers)
                if self.dagger is not None:
                    self.dagger.close()
                if board is not None:
                    board.close()
            if self.run is not None:
                self.plot(rows)
            for cb in self.callbacks:
                cb.on_train_end(self, rows)
            return rows

    def _start(self, pool: EnvPool, resume: bool, force: bool) -> tuple[int, list[dict]]:
        """Set the run up on ``pool``: models, optimisers and generator (restored from the
        checkpoint when resuming), config.toml and metrics.csv, the teacher's demonstrations,
        the losses. Returns the updates already done and their metrics rows."""
        cfg = self.cfg
        self.pool = pool
        self.actor, self.critic, self.target = build_models(cfg, pool.sizes)
        n, o, st, a = pool.sizes
        self.layout = FactoryLayout.from_sizes(n, o, a, st) if cfg.credit == "factors" else None
        self.opt_actor, self.opt_critic = _optimizers(cfg, self.actor, self.critic)
        self.gen = torch.Generator().manual_seed(cfg.seed)
        self.policy = Policy(self.actor, cfg.device, self.gen)
        start, rows = 0, []
        if self.run is not None:
            if self.run.prepare(resume, force, self.log):  # a checkpoint to resume
                start = self._restore()
                rows = self.run.read_metrics()[:start]
            atomic_write_text(self.run.config, dump_toml(cfg))
            self.run.start_metrics(start)
        self._describe()
        self.timing = dict.fromkeys(PHASES, 0.0)
        self.demos = self._teacher(pretrain=start == 0)
        self.critic_loss = CriticLoss(cfg, self.critic, self.target)
        self.actor_loss = ActorLoss(cfg, self.actor, self.layout, self.demos, self.gen)
        self.dagger = DAgger(cfg, self.env_fn) if cfg.teacher_dagger else None
        if self.dagger is not None and start:
            self.dagger.restore(self, self._dagger_state)
        return start, rows

    def _teacher(self, pretrain: bool):
        """The teacher's demonstrations as tensors (None without a teacher), the actor cloned on
        them first when the run starts (``qmarl.learn.teacher``; a resumed run was cloned already)."""
        cfg = self.cfg
        if cfg.teacher == "none":
            return None
        path = cfg.teacher_demos or (self.run.path / "teacher.npz" if self.run else None)
        t0 = time.perf_counter()
        demos = demonstrations(cfg, self.env_fn, path, log=self.log, progress=self.progress)
        self.timing["teacher"] += time.perf_counter() - t0
        self.log(
            f"teacher {cfg.teacher}: {len(demos.actions)} decisions of {len(demos.returns)} "
            f"episodes (its mean total reward {demos.returns.mean():.1f})"
        )
        if pretrain:
            t0 = time.perf_counter()
            pretrain_on_teacher(self.actor, demos, cfg, self.gen, log=self.log)
            self.timing["cloning"] += time.perf_counter() - t0
        dev = torch.device(cfg.device)
        return torch.as_tensor(demos.obs, device=dev), torch.as_tensor(demos.actions, device=dev)

    def _describe(self) -> None:
        pool = self.pool
        a, c = count_parameters(self.actor), count_parameters(self.critic)
        self.log(
            f"scheme {self.cfg.scheme}: {a} actor + {c} critic = {a + c} trainable parameters; "
            f"{pool.n_agents} agents, obs {pool.obs_dim}, state {pool.state_dim}, "
            f"{pool.n_actions} actions"
        )

    def _record(self, row: dict, board, update: int) -> None:
        """One update's row to TensorBoard and metrics.csv; a checkpoint (models, optimisers,
        generator) every ``checkpoint_every`` updates, at the end or on a signal."""
        if board is not None:
            for key, value in row.items():
                if key not in ("update", "episodes"):
                    board.add_scalar(key, float(value), int(row["episodes"]))
        if self.run is not None:
            self.run.append_metrics(row)
            last = update + 1 == self.cfg.updates
            if (update + 1) % self.cfg.checkpoint_every == 0 or last or self._stop_signal:
                self._save(update + 1)

    def _stopped(self, update: int) -> None:
        self.stopped_by = self._stop_signal
        where = self.run.path if self.run is not None else "the run directory"
        self.log(
            f"stopped by {self._stop_signal} after update {update + 1}; checkpoint written. "
            f"Resume with: qmarl train --out {where} --resume"
        )

    def _collect(self, update: int):
        """One episode from every environment, actions sampled from the shared actor."""
        cfg = self.cfg
        seeds = [cfg.seed * 100_003 + update * cfg.envs + k for k in range(cfg.envs)]

        def check(r: Round) -> None:
            if not np.all(np.isfinite(r.next_obs)):
                raise QmarlError(
                    f"scheme {cfg.scheme}, update {update + 1}: non-finite observation from the environment"
                )

        ep = rollout(
            self.pool, self.policy, seeds, greedy=False, on_round=check, timing=self.timing
        )
        keys = ("obs", "states", "actions", "rewards", "shares", "next_obs", "next_states", "dones")
        if cfg.credit == "factors":
            keys += ("terms",)
        dev = torch.device(cfg.device)
        batch = {k: torch.as_tensor(ep.stacked(k), device=dev) for k in keys}
        for k in ("obs", "states", "next_obs", "next_states", "rewards", "shares", "terms"):
            if k in batch:
                batch[k] = batch[k].float()
        batch["dones"] = batch["dones"].float()
        return batch, ep.final_infos

    def _update(self, b: dict, update: int) -> dict:
        """``cfg.epochs`` gradient steps of actor and critic on one collected batch.

        With the defaults this is Algorithm 1 literally: the TD error ``y_t`` on the target
        critic weights every agent's log-probability (MAPG), the critic minimises ``sum_t y_t^2``.
        The options (``advantage = "gae"``, ``reward_scale``, ``entropy_coef``, ``clip_ratio``,
        ``normalize_advantage``, ``max_grad_norm``, ``lr_decay``) are documented in
        :class:`qmarl.config.TrainConfig` and measured in docs/learning.md.
        """
        cfg = self.cfg
        if self.critic is None:
            return {"actor_loss": 0.0, "critic_loss": 0.0, "entropy": 0.0}
        if cfg.lr_decay:
            frac = 1.0 - update / cfg.updates
            for opt, lr in ((self.opt_actor, cfg.actor_lr), (self.opt_critic, cfg.critic_lr)):
                for group in opt.param_groups if opt is not None else ():
                    group["lr"] = lr * frac
        rewards = {"shares": b.get("shares"), "factors": b.get("terms")}.get(
            cfg.credit, b["rewards"]
        )
        rewards = rewards * cfg.reward_scale if cfg.reward_scale != 1.0 else rewards
        returns = adv = old_logp = None
        if cfg.advantage == "gae":
            adv, returns = gae(self.critic, b, rewards, cfg.gamma, cfg.gae_lambda)
        for _ in range(cfg.epochs):
            critic_loss, weight = self.critic_loss(b, rewards, adv, returns)
            actor_loss, entropy, old_logp = self.actor_loss(b, weight, old_logp)
            self._step(critic_loss, actor_loss, update)
        return {
            "actor_loss": actor_loss.item(),
            "critic_loss": critic_loss.item(),
            "entropy": entropy.item(),
        }

    def _step(self, critic_loss, actor_loss, update: int) -> None:
        """Backward both losses (finite, or a one-line error), clip the gradients, Adam steps."""
        opt_a, opt_c = self.opt_actor, self.opt_critic
        for name, value in (("critic loss", critic_loss), ("actor loss", actor_loss)):
            self._check_finite(name, value, update)
        opt_c.zero_grad()
        critic_loss.backward()
        if opt_a is not None:
            opt_a.zero_grad()
            actor_loss.backward()
        for name, module in (("actor", self.actor), ("critic", self.critic)):
            params = list(module.parameters())
            grads = [p.grad for p in params if p.grad is not None]
            if not grads:
                continue
            total = torch.nn.utils.get_total_norm(grads)  # (clip_grad_norm_'s own two steps)
            if not torch.isfinite(total):  # one check for all; then which one it was
                for pname, p in module.named_parameters():
                    if p.grad is not None and not torch.isfinite(p.grad).all():
                        self._check_finite(f"gradient of {name}.{pname}", p.grad.sum(), update)
            if self.cfg.max_grad_norm > 0:
                torch.nn.utils.clip_grads_with_norm_(params, self.cfg.max_grad_norm, total)
        opt_c.step()
        if opt_a is not None:
            opt_a.step()

    def _check_finite(self, name: str, value: torch.Tensor, update: int) -> None:
        if torch.isfinite(value).all():
            return
        note = ""
        if self.run is not None and self.run.checkpoint.exists():
            note = f"; the last good state is in {self.run.checkpoint}"
        raise QmarlError(f"scheme {self.cfg.scheme}, update {update + 1}: non-finite {name}{note}")

    # -- checkpoints ---------------------------------------------------------------------------
    def _save(self, updates_done: int) -> None:
        actor, critic, target, gen = self.actor, self.critic, self.target, self.gen
        opt_a, opt_c = self.opt_actor, self.opt_critic
        self.run.save_checkpoint(
            {
                "scheme": self.cfg.scheme,
                "config": asdict(self.cfg),
                "update": updates_done,
                "sizes": self.pool.sizes,
                "actor": actor.state_dict(),
                "critic": None if critic is None else critic.state_dict(),
                "target": None if target is None else target.state_dict(),
                "opt_actor": None if opt_a is None else opt_a.state_dict(),
                "opt_critic": None if opt_c is None else opt_c.state_dict(),
                "generator": gen.get_state(),
                "dagger": None if self.dagger is None else self.dagger.state(),
            }
        )

    def _restore(self) -> int:
        """Models, optimisers and generator from the run's checkpoint (and the config values it
        fixes); the updates it holds."""
        actor, critic, target, gen = self.actor, self.critic, self.target, self.gen
        opt_a, opt_c = self.opt_actor, self.opt_critic
        path = self.run.checkpoint
        state = self.run.load_checkpoint()
        self._dagger_state = state.get("dagger")
        check_checkpoint(state, path, self.cfg.scheme, self.pool.sizes)
        for key, value in resume_config(self.cfg, state, path).items():
            setattr(self.cfg, key, value)  # (before config.toml and the teacher read them)
        try:
            actor.load_state_dict(state["actor"])
            if critic is not None:
                critic.load_state_dict(state["critic"])
                target.load_state_dict(state["target"])
                opt_c.load_state_dict(state["opt_critic"])
            if opt_a is not None:
                opt_a.load_state_dict(state["opt_actor"])
            gen.set_state(state["generator"])
        except (KeyError, RuntimeError, ValueError) as exc:
            raise CheckpointError(
                f"{path}: does not fit this run ({str(exc).splitlines()[0][:120]})"
            ) from None
        return checkpoint_updates(state, path)

    # -- signals -------------------------------------------------------------------------------
    def _install_signal_handlers(self):
        import threading

        if threading.current_thread() is not threading.main_thread():
            return None

        def handler(signum, frame):
            self._stop_signal = signal.Signals(signum).name

        return {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}

    @staticmethod
    def _restore_signal_handlers(handlers) -> None:
        for s, h in (handlers or {}).items():
            signal.signal(s, h)

    # -- plots ---------------------------------------------------------------------------------
    def plot(self, rows: list[dict]) -> None:
        plot_curves(
            rows, self.run.curves, title=f"{self.cfg.scheme} on {Path(self.cfg.scenario).stem}"
        )


def _optimizers(cfg: TrainConfig, actor, critic):
    """Adam for the actor (None when it has no parameters) and the critic (None without one):
    the per-tensor step, the multi-tensor step's bits (tests/test_same_bits.py) and faster for
    a few small tensors."""
    opt_a = (
        torch.optim.Adam(
            actor.parameters(), lr=cfg.actor_lr, weight_decay=cfg.weight_decay, foreach=False
        )
        if count_parameters(actor)
        else None
    )
    opt_c = (
        torch.optim.Adam(
            critic.parameters(), lr=cfg.critic_lr, weight_decay=cfg.weight_decay, foreach=False
        )
        if critic is not None
        else None
    )
    return opt_a, opt_c


def _row(update: int, envs: int, batch: dict, infos: list[dict], losses: dict) -> dict:
    """metrics.csv's row of one update: its number, the training episodes so far, the mean
    total reward and Table IV metrics of its ``envs`` episodes, the losses, physics events."""
    eps = [info["factory"]["episode"] for info in infos]
    row = {
        "update": update + 1,
        "episodes": (update + 1) * envs,
        "total_reward": float(batch["rewards"].sum(dim=0).mean()),
    }
    for key in TABLE4_KEYS:
        row[key] = float(np.mean([e[key] for e in eps]))
    row |= losses
    row["timeouts"] = int(sum(e["timeouts"] for e in eps))
    row["robot_contacts"] = int(sum(e["robot_contacts"] for e in eps))
    return row


def _tensorboard(run: RunDir | None):
    """A TensorBoard writer into ``RUN/tensorboard`` when tensorboard is installed."""
    if run is None:
        return None
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(log_dir=str(run.path / "tensorboard"))


def _progress(it, total: int, start: int, enabled: bool):
    if not enabled:
        return it
    from tqdm import tqdm

    return tqdm(it, total=total, initial=start, unit="update", dynamic_ncols=True, desc="train")
