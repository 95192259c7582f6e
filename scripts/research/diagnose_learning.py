"""Measurements behind docs/learning.md's diagnosis, one subcommand per cause.

    python scripts/research/diagnose_learning.py returns     # discounted returns vs the critic's range
    python scripts/research/diagnose_learning.py reward      # what QC and the large quantity cost
    python scripts/research/diagnose_learning.py init        # how far from uniform untrained actors are
    python scripts/research/diagnose_learning.py herding RUN_DIR [RUN_DIR ...]  # greedy vs sampled
    python scripts/research/diagnose_learning.py factors     # where the rule's margin comes from
    python scripts/research/diagnose_learning.py lightcone   # which inputs each readout qubit can see
    python scripts/research/diagnose_learning.py capacity    # can each actor represent the rule at all?
    python scripts/research/diagnose_learning.py quantity [RUN_DIR ...]  # the quantity's delayed credit
    python scripts/research/diagnose_learning.py terms       # each factor's signal in each reward term
    python scripts/research/diagnose_learning.py robustness RUN_DIR [RUN_DIR ...]  # Fig. 5 over seeds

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
from qmarl.learn.trainer import Policy, build_models
from qmarl.models.codec import FACTOR_CREDIT, REWARD_TERMS, FactoryLayout
from qmarl.run.envpool import EnvPool, env_sizes
from qmarl.run.evaluate import EVAL_SEED_OFFSET, load_policy
from qmarl.run.rollout import rollout
from qmarl.runtime import configure_torch

SEEDS = 20


def play(env, choose, seeds=SEEDS, gamma=0.99, offset=EVAL_SEED_OFFSET, rng_offset=0):
    """Episodes of ``choose(obs (N, O), rng) -> actions`` (reset seed ``offset + e``, action
    rng seeded ``rng_offset + e``), played by the project's one episode loop
    (:func:`qmarl.run.rollout.rollout`); per episode the total reward, the discounted return at
    t = 0 and t = T/2, and per round the observations, actions and each AMR's reward share."""
    out = []
    pool = EnvPool(lambda: env, 1)  # (not closed: the caller's env plays on)
    for e in range(seeds):
        rng = np.random.default_rng(rng_offset + e)
        ep = rollout(pool, None, [offset + e], remote=lambda flat, rng=rng: choose(flat, rng))
        r = ep.stacked("rewards")[:, 0]
        disc = [sum(gamma**i * x for i, x in enumerate(r[t:])) for t in (0, len(r) // 2)]
        out.append(
            {
                "total": r.sum(),
                "G0": disc[0],
                "Gmid": disc[1],
                "obs": ep.stacked("obs")[:, 0],
                "actions": ep.stacked("actions")[:, 0],
                "shares": ep.stacked("shares")[:, 0],
                "terms": ep.stacked("terms")[:, 0],
            }
        )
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


def _obs(env, choose, episodes: int, offset: int) -> np.ndarray:
    """Observations (rows of one AMR each) met while ``choose`` plays ``episodes`` episodes."""
    res = play(env, choose, episodes, offset=offset, rng_offset=offset)
    return np.concatenate([r["obs"].reshape(-1, r["obs"].shape[-1]) for r in res]).astype(
        np.float32
    )


def cmd_factors(args) -> None:
    """The rule's margin over the random walk, factor by factor (never QC throughout)."""
    env = _env()
    lay = FactoryLayout.from_sizes(*[env_sizes(env)[i] for i in (0, 1, 3)])
    m, levels, _ = lay.factors
    rule = _rule(env)

    def mix(dest: str, qty: str):
        def choose(x, rng):
            ri, rp, _ = lay.split(rule(x, rng))
            n = len(x)
            i = ri if dest == "rule" else rng.integers(0, m, n)
            p = {"rule": rp, "random": rng.integers(0, levels, n)}.get(qty)
            p = np.full(n, int(qty)) if p is None else p
            return lay.action(i, p, np.zeros(n, int))

        return choose

    print(f"destination x quantity, rule or random (never QC), {SEEDS} episodes: total reward")
    for dest in ("random", "rule"):
        for qty in ("random", "rule", "0", str(levels - 1)):
            res = play(env, mix(dest, qty))
            tot = [r["total"] for r in res]
            label = f"destination {dest}, quantity {qty if qty in ('random', 'rule') else 'level ' + qty}"
            print(f"  {label:40s} {np.mean(tot):7.1f} +- {np.std(tot):5.1f}")


def cmd_lightcone(args) -> None:
    """Mean |d<Z_r>/dx_k| of each readout qubit r over each observation entry k."""
    env = _env()
    sizes = env_sizes(env)
    x0 = torch.as_tensor(_obs(env, _rule(env), 3, EVAL_SEED_OFFSET))
    names = ["bit"] * FactoryLayout.from_sizes(sizes[0], sizes[1], sizes[3]).bits
    names += ["load"] + ["W"] * (sizes[1] - len(names) - 3) + ["prec", "t/T"]
    for wiring in ("natural", "lightcone"):
        cfg = TrainConfig(model={"proposed": {"readout": "factored", "wiring": wiring}})
        actor, _, _ = build_models(cfg, sizes)
        print(f"wiring {wiring}: readout qubit (factor) x observation entry " + " ".join(names))
        labels = ["dest"] * 2 + ["qty"] * 2 + ["QC"] * 2
        for r in range(actor.factors.shape[0]):
            x = x0.clone().requires_grad_(True)
            z = actor.vqc(x if actor.order is None else x[:, actor.order])
            (g,) = torch.autograd.grad(z[:, r].sum(), x)
            row = " ".join(f"{v:5.2f}" for v in g.abs().mean(0).tolist())
            print(f"  Z_{r} ({labels[r] if r < len(labels) else '?':4s}) {row}")


def cmd_capacity(args) -> None:
    """Behaviour-clone the rule into each untrained actor (cross-entropy on the rule's actions
    over observations from rule and random play), then play the clone on held-out episodes: a
    clone near the rule's score means the architecture can represent a rule-level policy."""
    env = _env()
    sizes = env_sizes(env)
    rule = _rule(env)
    n_act = sizes[3]
    x = np.concatenate(
        [
            _obs(env, rule, 15, 777_000),
            _obs(env, lambda xx, rng: rng.integers(0, n_act, len(xx)), 15, 778_000),
        ]
    )
    y = torch.as_tensor(rule(x, None))
    x = torch.as_tensor(x)
    print(f"behaviour cloning the rule on {len(x)} observations, 400 Adam steps")
    for scheme, model, lr in (
        ("proposed", {"readout": "paper"}, 0.05),
        ("proposed", {"readout": "factored"}, 0.05),
        ("proposed", {"readout": "factored", "wiring": "lightcone"}, 0.05),
        ("comp2", {}, 0.01),
        ("comp3", {}, 0.01),
    ):
        for seed in range(2):
            cfg = TrainConfig(scheme=scheme, seed=seed, model={scheme: model})
            actor, _, _ = build_models(cfg, sizes)
            opt = torch.optim.Adam(actor.parameters(), lr=lr)
            for _ in range(400):
                loss = torch.nn.functional.cross_entropy(actor(x), y)
                opt.zero_grad()
                loss.backward()
                opt.step()
            with torch.no_grad():
                acc = float((actor(x).argmax(-1) == y).float().mean())
            clone = Policy(actor, generator=torch.Generator().manual_seed(seed))
            tot = np.mean([r["total"] for r in play(env, lambda xx, rng, c=clone: c.act(xx, True))])
            label = f"{scheme} {model or ''}"
            print(f"  {label:52s} seed {seed}: agreement {acc:.2f}, greedy clone {tot:7.1f}")


def cmd_quantity(args) -> None:
    """What choosing the large quantity does to an AMR's own reward share in the same round,
    by its load (random walk, never QC), and what trained policies choose at each load."""
    env = _env()
    lay = FactoryLayout.from_sizes(*[env_sizes(env)[i] for i in (0, 1, 3)])
    m, levels, _ = lay.factors
    bins = np.array([0.0, 0.2, 0.4, 0.6, 0.8, 1.01])

    def random_never_qc(x, rng):
        n = len(x)
        p = rng.integers(0, levels, n)
        return lay.action(rng.integers(0, m, n), p, np.zeros(n, int))

    res = play(env, random_never_qc)
    load = np.concatenate([r["obs"][..., lay.own_load].ravel() for r in res])
    level = np.concatenate([lay.split(r["actions"])[1].ravel() for r in res])
    share = np.concatenate([r["shares"].ravel() for r in res])
    print(f"own reward share in the same round, random walk never QC, {SEEDS} episodes")
    print("  own load      n   smallest   largest   largest - smallest")
    for lo, hi in zip(bins[:-1], bins[1:], strict=True):
        k = (load >= lo) & (load < hi)
        small, large = share[k & (level == 0)].mean(), share[k & (level == levels - 1)].mean()
        print(
            f"  [{lo:.1f}, {min(hi, 1):.1f})  {k.sum():5d}   {small:7.2f}  {large:7.2f}   {large - small:+7.2f}"
        )
    for run in args.runs:
        cfg, actor = load_policy(run)
        policy = Policy(actor, generator=torch.Generator().manual_seed(0))
        x = torch.as_tensor(
            _obs(env, lambda xx, rng, pol=policy: pol.act(xx, False), 5, EVAL_SEED_OFFSET)
        )
        with torch.no_grad():
            prob = torch.softmax(actor(x), -1).numpy()
        _, p, _ = lay.split(np.arange(prob.shape[1]))
        large = prob[:, p == levels - 1].sum(1)
        at = np.clip(np.digitize(x[:, lay.own_load].numpy(), bins[1:-1]), 0, len(bins) - 2)
        by_bin = " ".join(
            f"{large[at == b].mean():.2f}" if (at == b).any() else "  - "
            for b in range(len(bins) - 1)
        )
        print(f"  {run}: P(largest quantity) by own-load bin (as above): {by_bin}")


def cmd_terms(args) -> None:
    """How much of an AMR's discounted return-to-go each reward term carries, and how much of
    it each action factor moves (random walk, never QC, 40 episodes): the signal a factor's
    policy gradient sees, and the noise the terms it does not move add to it."""
    env = _env()
    lay = FactoryLayout.from_sizes(*[env_sizes(env)[i] for i in (0, 1, 3)])
    m, levels, _ = lay.factors
    names = list(REWARD_TERMS)

    def random_never_qc(x, rng):
        n = len(x)
        return lay.action(rng.integers(0, m, n), rng.integers(0, levels, n), np.zeros(n, int))

    res = play(env, random_never_qc, seeds=40)
    rtg = []
    for r in res:  # (T, N, J) discounted return-to-go of every term
        g, run = np.zeros_like(r["terms"]), np.zeros_like(r["terms"][0])
        for t in range(len(g) - 1, -1, -1):
            run = r["terms"][t] + 0.99 * run
            g[t] = run
        rtg.append(g)
    g = np.concatenate(rtg).reshape(-1, len(names))
    per_round = np.concatenate([r["terms"] for r in res]).reshape(-1, len(names))
    load = np.concatenate([r["obs"][..., lay.own_load].ravel() for r in res])
    dest, level, _ = (
        np.concatenate(f).ravel() for f in zip(*[lay.split(r["actions"]) for r in res], strict=True)
    )
    print("per AMR and round, std of each weighted term and of its discounted return-to-go")
    print("  term        round   return-to-go")
    for j, name in enumerate(names):
        print(f"  {name:10s} {per_round[:, j].std():6.3f}   {g[:, j].std():6.2f}")
    print(f"  {'share':10s} {per_round.sum(1).std():6.3f}   {g.sum(1).std():6.2f}")

    def effect(mask_a, mask_b, cols):
        x, y = g[mask_a][:, cols].sum(1), g[mask_b][:, cols].sum(1)
        se = np.sqrt(x.var() / len(x) + y.var() / len(y))
        return x.mean() - y.mean(), se

    for factor, choice, bins in (
        ("quantity (largest - smallest)", level == levels - 1, [0.0, 0.2, 0.4, 0.6, 1.01]),
        ("destination (W2 - W1)", dest == 1, [0.0, 1.01]),
    ):
        key = "quantity" if factor.startswith("quantity") else "destination"
        credited = [names.index(t) for t in FACTOR_CREDIT[key]]
        print(f"{factor}: effect on the return-to-go +- its standard error, by own load")
        print(
            "  own load      n   per term (" + ", ".join(names) + ")   whole share   credited terms"
        )
        for lo, hi in zip(bins[:-1], bins[1:], strict=True):
            k = (load >= lo) & (load < hi)
            per = [effect(k & choice, k & ~choice, [j])[0] for j in range(len(names))]
            tot, tot_se = effect(k & choice, k & ~choice, list(range(len(names))))
            cr, cr_se = effect(k & choice, k & ~choice, credited)
            print(
                f"  [{lo:.1f}, {min(hi, 1):.1f})  {k.sum():5d}   "
                + " ".join(f"{v:+6.2f}" for v in per)
                + f"   {tot:+6.2f} +- {tot_se:4.2f}   {cr:+6.2f} +- {cr_se:4.2f}"
            )


def cmd_robustness(args) -> None:
    """Fig. 5 on trained runs (e.g. one per seed): per phase of the precision schedule (random
    set, 61.9 %, 95.8 %, 97.1 %), the delivered precision and the QC rate, each a mean with its
    95 % CI over the runs, each run 10 greedy plays of the 60-round schedule."""
    import factory3d as f3d
    from qmarl.reproduce import FIG5_PHASE_ROUNDS, confidence_interval
    from qmarl.reproduce.orchestrate import FIG5_ROUNDS
    from qmarl.reproduce.report import fig5_summary
    from qmarl.reproduce.tasks import robustness_run

    opts = {"precision_schedule": f3d.PrecisionSchedule.robustness(FIG5_PHASE_ROUNDS)}
    res = [
        fig5_summary(robustness_run(run, 10, FIG5_ROUNDS, env_factory, opts), FIG5_PHASE_ROUNDS)
        for run in args.runs
    ]
    for key, fmt in (
        ("phase_precision", "{:.1f} +- {:.1f}"),
        ("phase_qc_rate", "{:.2f} +- {:.2f}"),
    ):
        cols = np.array([r[key] for r in res])
        cells = [fmt.format(*confidence_interval(list(cols[:, j]))) for j in range(cols.shape[1])]
        print(f"  {key:16s} " + ", ".join(cells))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    sub.add_parser("returns").set_defaults(fn=cmd_returns)
    sub.add_parser("reward").set_defaults(fn=cmd_reward)
    sub.add_parser("init").set_defaults(fn=cmd_init)
    sub.add_parser("factors").set_defaults(fn=cmd_factors)
    sub.add_parser("lightcone").set_defaults(fn=cmd_lightcone)
    sub.add_parser("capacity").set_defaults(fn=cmd_capacity)
    sub.add_parser("terms").set_defaults(fn=cmd_terms)
    q = sub.add_parser("quantity")
    q.add_argument("runs", nargs="*")
    q.set_defaults(fn=cmd_quantity)
    r = sub.add_parser("robustness")
    r.add_argument("runs", nargs="+")
    r.set_defaults(fn=cmd_robustness)
    h = sub.add_parser("herding")
    h.add_argument("runs", nargs="+")
    h.set_defaults(fn=cmd_herding)
    args = p.parse_args(argv)
    configure_torch()  # one thread, portable kernels: what the CLI runs
    args.fn(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
