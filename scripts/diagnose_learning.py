"""Measurements behind docs/learning.md's diagnosis, one subcommand per cause.

    python scripts/diagnose_learning.py returns     # discounted returns vs the critic's range
    python scripts/diagnose_learning.py reward      # what QC and the large quantity cost
    python scripts/diagnose_learning.py init        # how far from uniform untrained actors are
    python scripts/diagnose_learning.py herding RUN_DIR [RUN_DIR ...]  # greedy vs sampled

Every number is a mean over held-out evaluation seeds; the physics comes from the exact round
cache when it is warm (``qmarl physics warm``), so each subcommand takes seconds to minutes.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

import factory3d  # noqa: F401  (GL backend before mujoco)
from qmarl.cli.common import env_factory
from qmarl.config import TrainConfig
from qmarl.ctde import Policy, build_models
from qmarl.envpool import env_sizes
from qmarl.evaluate import EVAL_SEED_OFFSET, load_policy
from qmarl.layout import FactoryLayout

SEEDS = 20


def play(env, choose, seeds=SEEDS, gamma=0.99):
    """Episodes of ``choose(obs (N, O), rng) -> actions``; per episode the total reward, the
    discounted return at t = 0 and t = T/2, and the action counts."""
    out = []
    for e in range(seeds):
        rng = np.random.default_rng(e)
        obs, _ = env.reset(seed=EVAL_SEED_OFFSET + e)
        rewards, acts = [], []
        while env.agents:
            x = np.stack([obs[a] for a in env.possible_agents])
            a = np.asarray(choose(x, rng))
            acts.append(a)
            obs, r, *_ = env.step({ag: int(a[k]) for k, ag in enumerate(env.possible_agents)})
            rewards.append(r[env.possible_agents[0]])
        r = np.asarray(rewards)
        disc = [sum(gamma**i * x for i, x in enumerate(r[t:])) for t in (0, len(r) // 2)]
        out.append({"total": r.sum(), "G0": disc[0], "Gmid": disc[1], "actions": np.array(acts)})
    return out


def _env():
    return env_factory(TrainConfig())()


def _rule(env):
    cfg = TrainConfig(scheme="rule")
    actor, _, _ = build_models(cfg, env_sizes(env))
    return lambda x, rng: actor.choose(x)


def cmd_returns(args) -> None:
    env = _env()
    n_act = env.action_space(env.possible_agents[0]).n
    print(f"discounted returns (gamma 0.99), {SEEDS} episodes; quantum critic V in [-35, 35]")
    for name, choose in (
        ("comp4 (random)", lambda x, rng: rng.integers(0, n_act, len(x))),
        ("rule", _rule(env)),
    ):
        res = play(env, choose)
        g0, gm = np.mean([r["G0"] for r in res]), np.mean([r["Gmid"] for r in res])
        tot = np.mean([r["total"] for r in res])
        print(f"  {name:16s} total {tot:7.1f}   G(t=0) {g0:7.1f}   G(t=T/2) {gm:7.1f}")


def cmd_reward(args) -> None:
    env = _env()
    lay = FactoryLayout.from_sizes(*[env_sizes(env)[i] for i in (0, 1, 3)])
    m, levels, _ = lay.factors

    def random_with(q=None, p=None):
        def choose(x, rng):
            n = len(x)
            i = rng.integers(0, m, n)
            pp = rng.integers(0, levels, n) if p is None else np.full(n, p)
            qq = rng.integers(0, 2, n) if q is None else np.full(n, q)
            return lay.action(i, pp, qq)

        return choose

    print(f"random walk variants, {SEEDS} episodes: total reward")
    rows = [
        ("uniform (comp4)", random_with()),
        ("never QC", random_with(q=0)),
        ("always QC", random_with(q=1)),
        ("never QC, always small quantity", random_with(q=0, p=0)),
        ("never QC, always large quantity", random_with(q=0, p=levels - 1)),
    ]
    for k in range(m):
        rows.append(
            (
                f"all AMRs to W{k + 1}, never QC, large",
                lambda x, rng, k=k: np.full(len(x), lay.action(k, levels - 1, 0)),
            )
        )
    rows.append(("rule", _rule(env)))
    for name, choose in rows:
        res = play(env, choose)
        tot = [r["total"] for r in res]
        print(f"  {name:36s} {np.mean(tot):7.1f} +- {np.std(tot):5.1f}")


def cmd_init(args) -> None:
    env = _env()
    sizes = env_sizes(env)
    # observations from random play, as the untrained actor would see them
    xs = []
    for e in range(3):
        o, _ = env.reset(seed=EVAL_SEED_OFFSET + e)
        while env.agents:
            xs.append(np.stack([o[a] for a in env.possible_agents]))
            o, *_ = env.step({a: 0 for a in env.possible_agents})
    x = torch.as_tensor(np.concatenate(xs), dtype=torch.float32)
    print(f"untrained actors on {len(x)} observations (uniform: entropy {np.log(sizes[3]):.2f})")
    for scheme, model in (
        ("proposed", {}),
        ("proposed", {"readout": "factored"}),
        ("comp2", {}),
        ("comp3", {}),
    ):
        for seed in range(3):
            cfg = TrainConfig(scheme=scheme, seed=seed, model={scheme: model})
            actor, _, _ = build_models(cfg, sizes)
            with torch.no_grad():
                p = torch.softmax(actor(x), -1)
            ent = float(-(p * p.clamp_min(1e-12).log()).sum(-1).mean())
            label = f"{scheme} {model or ''}"
            sampled = np.mean(
                [
                    r["total"]
                    for r in play(
                        env,
                        lambda xx, rng, a=actor: Policy(
                            a, generator=torch.Generator().manual_seed(int(rng.integers(1 << 30)))
                        ).act(xx, greedy=False),
                        seeds=5,
                    )
                ]
            )
            print(
                f"  {label:38s} seed {seed}: entropy {ent:.2f}, mean max prob "
                f"{float(p.max(-1).values.mean()):.2f}, sampled play {sampled:7.1f}"
            )


def cmd_herding(args) -> None:
    for run in args.runs:
        cfg, actor = load_policy(run)
        env = env_factory(cfg)()
        for greedy in (True, False):
            policy = Policy(actor, generator=torch.Generator().manual_seed(0))
            res = play(env, lambda x, rng, p=policy, g=greedy: p.act(x, greedy=g))
            acts = np.concatenate([r["actions"] for r in res])  # (rounds, N)
            top = np.bincount(acts.ravel()).max() / acts.size
            same = float(np.mean([(row == row[0]).all() for row in acts]))
            tot = np.mean([r["total"] for r in res])
            with torch.no_grad():
                x = torch.as_tensor(
                    np.concatenate(
                        [np.stack([env.reset(seed=1)[0][a] for a in env.possible_agents])]
                    ),
                    dtype=torch.float32,
                )
                pmax = float(torch.softmax(actor(x), -1).max(-1).values.mean())
            mode = "greedy" if greedy else "sampled"
            print(
                f"  {run} {mode:8s}: total {tot:7.1f}; top action {100 * top:4.0f} % of decisions; "
                f"all AMRs identical in {100 * same:4.0f} % of rounds; mean max prob {pmax:.2f}"
            )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    sub.add_parser("returns").set_defaults(fn=cmd_returns)
    sub.add_parser("reward").set_defaults(fn=cmd_reward)
    sub.add_parser("init").set_defaults(fn=cmd_init)
    h = sub.add_parser("herding")
    h.add_argument("runs", nargs="+")
    h.set_defaults(fn=cmd_herding)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    args.fn(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
