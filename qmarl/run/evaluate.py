"""Greedy evaluation of a policy (paper §V: Table IV is the mean of 100 inference episodes)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from qmarl.config import TrainConfig
from qmarl.errors import CheckpointError
from qmarl.metrics import TABLE4_KEYS
from qmarl.run.build import build_models
from qmarl.run.envpool import EnvPool
from qmarl.run.rollout import Policy, rollout
from qmarl.run.rundir import RunDir, check_checkpoint, load_checkpoint

__all__ = ["evaluate_policy", "load_policy", "summarize"]

EVAL_SEED_OFFSET = 7_000_003  # evaluation episodes never reuse training seeds


def load_policy(
    run_dir: str | Path,
    sizes_of: Callable[[TrainConfig], list[int]] | None = None,
    device: str = "cpu",
):
    """(config, actor) of a run directory, from its checkpoint.

    ``sizes_of(config)`` gives the sizes of the environment the policy will drive; a
    checkpoint of another size is refused.
    """
    run = RunDir(run_dir)
    if not run.path.is_dir():
        raise CheckpointError(f"{run.path}: no such run directory")
    state = load_checkpoint(run.checkpoint)
    cfg = TrainConfig.from_dict(state["config"], str(run.checkpoint))
    cfg.device = device
    if sizes_of is not None:
        check_checkpoint(state, run.checkpoint, cfg.scheme, sizes_of(cfg))
    actor, _, _ = build_models(cfg, state["sizes"])
    try:
        actor.load_state_dict(state["actor"])
    except RuntimeError as exc:
        raise CheckpointError(
            f"{run.checkpoint}: actor weights do not fit ({str(exc).splitlines()[0][:100]})"
        ) from None
    actor.eval()
    return cfg, actor


def evaluate_policy(
    actor: torch.nn.Module,
    env_fn: Callable,
    episodes: int = 100,
    seed: int = 0,
    greedy: bool = True,
    device: str = "cpu",
    act_fn: Callable | None = None,
    progress: bool = False,
) -> list[dict]:
    """Run ``episodes`` episodes; return each episode's Table IV metrics and total reward.

    ``act_fn(obs (N, O)) -> actions (N,)`` replaces the in-process actor (remote policies).
    """
    policy = Policy(actor, device, torch.Generator().manual_seed(seed + 1))
    out = []
    with EnvPool(env_fn, 1, 0) as pool:
        it = range(episodes)
        if progress:
            from tqdm import tqdm

            it = tqdm(it, unit="ep", desc="evaluate", dynamic_ncols=True)
        for e in it:
            seeds = [EVAL_SEED_OFFSET + seed * 1009 + e]
            played = rollout(pool, policy, seeds, greedy, remote=act_fn)
            ep = played.final_infos[0]["factory"]["episode"]
            out.append(
                {"total_reward": played.total_reward()}
                | {k: float(ep[k]) for k in TABLE4_KEYS}
                | {"timeouts": ep["timeouts"]}
            )
    return out


def summarize(episodes: list[dict]) -> dict:
    """Mean and standard deviation over episodes of every metric."""
    keys = episodes[0].keys()
    return {
        k: {
            "mean": float(np.mean([e[k] for e in episodes])),
            "std": float(np.std([e[k] for e in episodes])),
        }
        for k in keys
    }
