"""MAPPO from TorchRL's own building blocks on the factory, the anchor our schemes are read against.

What a TorchRL user would write (the library's multi-agent PPO recipe), on the same environment,
episode budget and evaluation protocol as ``qmarl train`` + ``qmarl evaluate``:

* environment: ``factory3d.make_env("lcd_factory")`` (6 AMRs, 30 rounds, ``--drive``: planar by
  default, ``abstract`` for the paper's own factory) in
  TorchRL's ``PettingZooWrapper(return_state=True, categorical_actions=True)``, which groups
  the fleet as one ``amr`` group; ``--envs`` copies in a ``SerialEnv``;
* actor: one ``MultiAgentMLP`` (``share_params=True``, not centralised, 2 x 64, Tanh) giving
  the logits of a categorical ``ProbabilisticActor``, shared by every AMR (decentralised
  execution from ``z^n``, as the paper's actor);
* critic: an ``MLP`` (2 x 64, Tanh) on the global state ``s = state()`` (centralised
  training), its ``V(s)`` given to every agent of the group;
* ``GAE`` (gamma 0.99, lambda 0.95) and ``ClipPPOLoss`` (clip 0.2, entropy 0.01, critic 1.0,
  smooth-L1), Adam lr 3e-4 on both, gradient norm clipped at 1.0, 4 epochs per batch of
  ``--envs`` episodes in minibatches of ``--minibatch`` rounds;
* budget: ``--episodes`` training episodes in total across all environments (300, as our
  schemes);
* evaluation: ``qmarl.run.evaluate.evaluate_policy`` itself, 100 held-out episodes (reset seeds
  ``EVAL_SEED_OFFSET + seed * 1009 + e``), greedy (argmax) and sampled, Table IV metrics from
  ``infos[agent]["factory"]["episode"]``.

Prints a table: per seed and over seeds, mean total reward with the 95 % Student-t interval over
the seeds' means, parameter counts and wall time per 100 training episodes; writes
``summary.json``, per-seed ``curve.csv`` / ``evaluation.json`` under ``--out`` and, with
``--curve-csv``, the training curve over seeds (episode, mean, ci).

    python scripts/research/mappo_torchrl.py --seeds 3 --out runs/mappo \\
        --curve-csv docs/learning/mappo_curve.csv
"""

from __future__ import annotations

import argparse
import csv
import functools
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 9: 2.262}


def mean_ci(values) -> tuple[float, float]:
    """Mean and half-width of the 95 % Student-t interval (nan for one value)."""
    v = np.asarray(values, float)
    if len(v) < 2:
        return float(v.mean()), float("nan")
    return float(v.mean()), float(T95.get(len(v) - 1, 1.96) * v.std(ddof=1) / math.sqrt(len(v)))


def wrapped_env(scenario: str, seed: int, physics_cache: str | None, drive: str = "planar"):
    """The factory in TorchRL's PettingZoo wrapper (one ``amr`` group)."""
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper

    import factory3d

    env = factory3d.make_env(scenario, seed=seed, physics_cache=physics_cache, drive=drive)
    return PettingZooWrapper(env=env, return_state=True, categorical_actions=True, seed=seed)


def build(env, hidden: int, depth: int):
    """(policy, critic): the shared MultiAgentMLP actor and the centralised critic on ``state``."""
    import torch
    from tensordict.nn import TensorDictModule, TensorDictSequential
    from torch.distributions import Categorical
    from torchrl.modules import MLP, MultiAgentMLP, ProbabilisticActor

    action_spec = env.full_action_spec_unbatched["amr", "action"]
    n, n_actions = action_spec.shape[-1], action_spec.space.n
    obs_dim = env.observation_spec_unbatched["amr", "observation"].shape[-1]
    state_dim = env.observation_spec_unbatched["state"].shape[-1]
    actor_net = MultiAgentMLP(
        n_agent_inputs=obs_dim,
        n_agent_outputs=n_actions,
        n_agents=n,
        centralized=False,
        share_params=True,
        depth=depth,
        num_cells=hidden,
        activation_class=torch.nn.Tanh,
    )
    policy = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=[("amr", "observation")], out_keys=[("amr", "logits")]),
        spec=action_spec,
        in_keys=[("amr", "logits")],
        out_keys=[("amr", "action")],
        distribution_class=Categorical,
        return_log_prob=True,
        log_prob_key=("amr", "sample_log_prob"),
    )
    value_net = MLP(
        in_features=state_dim,
        out_features=1,
        depth=depth,
        num_cells=hidden,
        activation_class=torch.nn.Tanh,
    )
    critic = TensorDictSequential(
        TensorDictModule(value_net, in_keys=["state"], out_keys=["state_value_central"]),
        TensorDictModule(
            lambda v: v.unsqueeze(-2).expand(*v.shape[:-1], n, 1),
            in_keys=["state_value_central"],
            out_keys=[("amr", "state_value")],
        ),
    )
    return policy, critic, actor_net, value_net


class GreedyOrSampledActor:
    """``obs (N, O) -> logits (N, A)`` of the trained MultiAgentMLP, the interface our
    evaluation (:class:`qmarl.run.rollout.Policy`) drives: argmax when greedy, else a seeded sample."""

    def __init__(self, actor_net):
        self.net = actor_net

    def __call__(self, obs):
        return self.net(obs.unsqueeze(0)).squeeze(0)


def count(module) -> int:
    return sum(p.numel() for p in module.parameters())


def train_one(args, seed: int, out: Path, log) -> dict:
    import torch
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
    from torchrl.envs import SerialEnv
    from torchrl.objectives import ClipPPOLoss, ValueEstimators

    import factory3d
    from qmarl.run.evaluate import evaluate_policy

    torch.manual_seed(seed)
    rounds = factory3d.make_env(args.scenario, physics_cache="off", drive="abstract").horizon
    envs = SerialEnv(
        args.envs,
        [
            functools.partial(
                wrapped_env, args.scenario, seed * 1000 + i, args.physics_cache, args.drive
            )
            for i in range(args.envs)
        ],
    )
    envs.set_seed(seed)
    policy, critic, actor_net, value_net = build(envs, args.hidden, args.depth)
    frames_per_batch = args.envs * rounds  # one episode per environment per batch
    collector = Collector(
        envs,
        policy,
        frames_per_batch=frames_per_batch,
        total_frames=args.episodes * rounds,
        device="cpu",
        auto_register_policy_transforms=False,  # a feed-forward policy needs no InitTracker
    )
    buffer = ReplayBuffer(
        storage=LazyTensorStorage(frames_per_batch),
        sampler=SamplerWithoutReplacement(),
        batch_size=args.minibatch,
    )
    loss = ClipPPOLoss(
        actor_network=policy,
        critic_network=critic,
        clip_epsilon=args.clip,
        entropy_coeff=args.entropy,
        critic_coeff=1.0,
        normalize_advantage=False,
    )
    loss.set_keys(
        reward=("amr", "reward"),
        action=("amr", "action"),
        sample_log_prob=("amr", "sample_log_prob"),
        value=("amr", "state_value"),
        done=("amr", "done"),
        terminated=("amr", "terminated"),
    )
    loss.make_value_estimator(ValueEstimators.GAE, gamma=args.gamma, lmbda=args.lmbda)
    gae = loss.value_estimator
    optim = torch.optim.Adam(loss.parameters(), lr=args.lr)

    curve: list[float] = []
    t0 = time.perf_counter()
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(total=args.episodes, unit="ep", desc=f"mappo seed {seed}", dynamic_ncols=True)
    for data in collector:
        # Each environment ran exactly one episode of ``rounds`` rounds (shared reward).
        reward = data["next", "amr", "reward"][..., 0, 0]  # (envs, rounds)
        assert bool(data["next", "done"][:, -1].all()), "batch not aligned to episodes"
        curve.extend(reward.sum(-1).tolist())
        with torch.no_grad():
            gae(
                data,
                params=loss.critic_network_params,
                target_params=loss.target_critic_network_params,
            )
        buffer.extend(data.reshape(-1))
        for _ in range(args.epochs):
            for _ in range(frames_per_batch // args.minibatch):
                sub = buffer.sample()
                parts = loss(sub)
                total = parts["loss_objective"] + parts["loss_critic"] + parts["loss_entropy"]
                optim.zero_grad()
                total.backward()
                torch.nn.utils.clip_grad_norm_(loss.parameters(), args.max_grad_norm)
                optim.step()
        collector.update_policy_weights_()
        if bar is not None:
            bar.update(args.envs)
            bar.set_postfix(reward=f"{np.mean(curve[-10:]):.1f}")
    train_wall = time.perf_counter() - t0
    if bar is not None:
        bar.close()
    collector.shutdown()
    assert len(curve) == args.episodes, (len(curve), args.episodes)

    actor = GreedyOrSampledActor(actor_net)
    env_fn = functools.partial(
        factory3d.make_env, args.scenario, physics_cache=args.physics_cache, drive=args.drive
    )
    res = {
        "seed": seed,
        "train_wall_s": train_wall,
        "wall_per_100_episodes_s": 100 * train_wall / args.episodes,
        "actor_parameters": count(actor_net),
        "critic_parameters": count(value_net),
    }
    for mode in ("greedy", "sampled"):
        t1 = time.perf_counter()
        eps = evaluate_policy(actor, env_fn, args.eval_episodes, seed=seed, greedy=mode == "greedy")
        res[mode] = float(np.mean([e["total_reward"] for e in eps]))
        res[f"{mode}_table4"] = {
            k: float(np.mean([e[k] for e in eps])) for k in eps[0] if k != "total_reward"
        }
        res[f"{mode}_eval_wall_s"] = time.perf_counter() - t1
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "curve.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["episode", "total_reward"])
        w.writerows([e + 1, r] for e, r in enumerate(curve))
    (out / "evaluation.json").write_text(json.dumps(res, indent=1))
    torch.save(
        {"actor": actor_net.state_dict(), "critic": value_net.state_dict()}, out / "mappo.pt"
    )
    log(
        f"seed {seed}: greedy {res['greedy']:.1f}  sampled {res['sampled']:.1f}  "
        f"train {train_wall:.0f} s ({res['wall_per_100_episodes_s']:.0f} s / 100 episodes)"
    )
    res["curve"] = curve
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="lcd_factory")
    p.add_argument(
        "--drive", default="planar", choices=("abstract", "planar", "wheels"), help="round model"
    )
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--episodes", type=int, default=300, help="training episodes, all envs")
    p.add_argument("--envs", type=int, default=2, help="environments (episodes per batch)")
    p.add_argument("--epochs", type=int, default=4, help="PPO epochs per batch")
    p.add_argument("--minibatch", type=int, default=20, help="rounds per minibatch")
    p.add_argument("--hidden", type=int, default=64)
    p.add_argument("--depth", type=int, default=2)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--clip", type=float, default=0.2)
    p.add_argument("--entropy", type=float, default=0.01)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--lmbda", type=float, default=0.95)
    p.add_argument("--max-grad-norm", type=float, default=1.0)
    p.add_argument("--eval-episodes", type=int, default=100)
    p.add_argument(
        "--physics-cache", default=None, help="SQLite file or off (default: the user cache)"
    )
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", required=True)
    p.add_argument("--curve-csv", default=None, help="write episode,mean,ci over seeds here")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    if args.episodes % args.envs or (args.envs * 30) % args.minibatch:
        raise SystemExit("--episodes must be a multiple of --envs, a batch of --minibatch")
    import warnings

    import torch

    import factory3d  # noqa: F401  (GL backend before mujoco)

    warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested")
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    results = [train_one(args, s, out / f"s{s}", print) for s in seeds]

    curves = np.array([r["curve"] for r in results])
    summary = {
        "args": vars(args),
        "greedy": mean_ci([r["greedy"] for r in results]),
        "sampled": mean_ci([r["sampled"] for r in results]),
        "actor_parameters": results[0]["actor_parameters"],
        "critic_parameters": results[0]["critic_parameters"],
        "wall_per_100_episodes_s": float(
            np.median([r["wall_per_100_episodes_s"] for r in results])
        ),
        "final_training_reward": mean_ci(curves[:, -20:].mean(1)),
        "seeds": [{k: v for k, v in r.items() if k != "curve"} for r in results],
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    if args.curve_csv:
        path = Path(args.curve_csv)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        with open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["episode", "mean", "ci"])
            for e in range(curves.shape[1]):
                m, h = mean_ci(curves[:, e])
                w.writerow([e + 1, f"{m:.3f}", f"{h:.3f}"])
        tmp.replace(path)

    n_par = summary["actor_parameters"] + summary["critic_parameters"]
    print()
    print(
        f"MAPPO (TorchRL), {args.scenario} ({args.drive}), {args.episodes} episodes, "
        f"{len(results)} seeds"
    )
    print("| | greedy | sampled | parameters (actor + critic) | wall / 100 episodes [s] |")
    print("|---|---|---|---|---|")
    for r in results:
        print(
            f"| seed {r['seed']} | {r['greedy']:.1f} | {r['sampled']:.1f} | | "
            f"{r['wall_per_100_episodes_s']:.0f} |"
        )
    g, s = summary["greedy"], summary["sampled"]
    print(
        f"| mean +- 95 % CI | {g[0]:.1f} +- {g[1]:.1f} | {s[0]:.1f} +- {s[1]:.1f} | "
        f"{n_par:,} ({summary['actor_parameters']:,} + {summary['critic_parameters']:,}) | "
        f"{summary['wall_per_100_episodes_s']:.0f} (median) |"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
