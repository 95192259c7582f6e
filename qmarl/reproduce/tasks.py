"""The reproduction's tasks: module-level functions, since they run in other processes."""

from __future__ import annotations

import json
from collections.abc import Callable

from qmarl.config import TrainConfig
from qmarl.io import atomic_write_text
from qmarl.learn.trainer import Trainer
from qmarl.reproduce.encoding import run_encoding_experiment
from qmarl.run.envpool import EnvPool
from qmarl.run.evaluate import evaluate_policy, load_policy, summarize
from qmarl.run.rollout import Policy, rollout
from qmarl.run.rundir import RunDir, checkpoint_updates
from qmarl.runtime import configure_torch


def train_and_evaluate(cfg_dict: dict, run_dir: str, eval_episodes: int, env_fn: Callable) -> dict:
    """Train (or resume, or skip) one run and evaluate it greedily; returns its evaluation."""
    configure_torch()  # one thread, portable kernels (qmarl.runtime)
    cfg = TrainConfig.from_dict(cfg_dict, run_dir)
    run = RunDir(run_dir)
    done_file = run.path / "evaluation.json"
    if done_file.exists():
        return json.loads(done_file.read_text())
    resume = run.checkpoint.exists()
    if resume:
        state = run.load_checkpoint()
        finished = checkpoint_updates(state, run.checkpoint) >= cfg.updates
    else:
        finished = False
    if not finished:
        Trainer(cfg, env_fn(cfg), out=run_dir, log=lambda *a: None, progress=False).train(
            resume=resume, force=not resume
        )
    _, actor = load_policy(run_dir)
    episodes = evaluate_policy(actor, env_fn(cfg), eval_episodes, seed=cfg.seed)
    result = {
        "scheme": cfg.scheme,
        "seed": cfg.seed,
        "episodes": episodes,
        "summary": summarize(episodes),
    }
    atomic_write_text(done_file, json.dumps(result))
    return result


def robustness_run(run_dir: str, runs: int, rounds: int, env_fn: Callable, options: dict) -> dict:
    """Fig. 5: the trained proposed policy over ``rounds`` rounds in phases of input precision
    (``options`` carries the factory's precision schedule)."""
    configure_torch()  # one thread, portable kernels (qmarl.runtime)
    cfg, actor = load_policy(run_dir)
    cfg.env = cfg.env | {"episode_rounds": rounds}
    policy = Policy(actor)
    precision, qc = [], []
    with EnvPool(env_fn(cfg), 1, 0) as pool:
        for r in range(runs):
            played = rollout(pool, policy, [9_000_000 + r], greedy=True, options=options)
            facts = [rnd.infos[0]["factory"] for rnd in played.rounds]
            precision.append([f["precision"] for f in facts])
            qc.append([f["qc_requests"] / pool.n_agents for f in facts])
    return {"precision": precision, "qc_rate": qc}


def encoding_run(encoding: str, seed: int, steps: int) -> list[float]:
    """Fig. 6: one MSE curve of the state-encoding mini-experiment."""
    configure_torch()  # one thread, portable kernels (qmarl.runtime)
    return run_encoding_experiment(encoding, seed, steps)
