"""The fair tuning protocol of docs/learning.md ("Beating the rule"), as one resumable script.

Every learning scheme gets the same candidate configurations (``CANDIDATES``: its tuned
config with the options of each candidate on top). Phase ``tune`` trains each candidate on
the tuning seeds and evaluates it greedy and sampled on held-out episodes; phase ``final``
trains each scheme's chosen candidate (the best mean of greedy and sampled over the tuning
seeds, or ``--choose scheme=candidate``) on seeds never looked at and evaluates it the same
way, beside the references (``rule``, ``rule_tuned`` (configs/rule.toml), ``planner``, ``comp4``:
evaluated, never trained).
Every (scheme, candidate, seed) result is a JSON file under ``--out``; a rerun skips the ones
that exist, so the protocol can be stopped and resumed, and every probe's row is kept.

    python scripts/research/tuning_protocol.py tune --drive abstract --out runs/protocol/abstract
    python scripts/research/tuning_protocol.py final --drive abstract --out runs/protocol/abstract
    python scripts/research/tuning_protocol.py final --drive planar --out runs/protocol/planar \\
        --choose-from runs/protocol/abstract

``--round 2`` (the default) is the protocol's second round: the candidates of round 1 plus two
with the planner as a teacher (``qmarl.learn.teacher``), the choice among all of them on the same
tuning seeds, the final table on seeds 40-44, which neither round looked at. ``--round 1``
reproduces the first round (its final seeds 30-34). ``--round 3`` measures the quantum actor's
named options (trainable input and output scaling, data re-uploading) against round 2's choice
``teach3``, each paired against it on the same seeds and episodes (final seeds 60-64).
``--round 4`` gives each scheme's config as it is (``default``, round 3's choice) what the tuned
rule knows: as its prior, as its teacher's base policy, or both (final seeds 70-74). ``--round 5``
measures DAgger with the planner (``train.teacher_dagger``) and a sharper prior against round 4's
``best`` (final seeds 80-84); ``--round 6`` the cloning loss at a temperature
(``train.teacher_temperature``) against round 5's ``best`` (final seeds 90-94); ``--round 7``
the cloning's weight raised with its temperature, against round 6's ``temp2`` (final seeds
100-104); ``--round 8`` a temperature of 3 (final seeds 110-114); ``--round 9`` a teacher that
keeps its base rule's choice on near-ties (``model.planner.margin``, final seeds 120-124);
``--round 10`` a wider margin and a sharper clone of that teacher (final seeds 130-134);
``--round 11`` comp1 and comp3 as they are and at round 9's ``m10`` (final seeds 120-124);
``--round 12`` the teacher's Q from 4 sampled futures (final seeds 140-144); ``--round 13``
round 10's sharper clone, chosen on the physics factory (``tune --drive planar``; final seeds
150-154); ``--round 14`` comp1 with proposed's actor (final seeds 150-154, round 13's);
``--round 16`` comp3's update step (lr decay, a halved learning rate) on tuning seeds 0-9, final
seeds 160-169. Phase
``teach`` only plays the teacher's demonstrations the phases after it read (tuning and final
seeds, or ``--seeds``).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import time
from pathlib import Path

import numpy as np
from protocol_rounds import (  # (beside this script)
    BASELINES,
    ROUND2,
    ROUND_TUNING_SEEDS,
    ROUNDS,
    TEACHER,
    candidate_sets,
)

from qmarl.config import apply_overrides  # noqa: E402

LEARNERS = ("proposed", "comp1", "comp2", "comp3")
REFERENCES = ("comp4", "rule", "rule_tuned", "planner", "teacher")
# rule: the rule with its defaults (the learners' prior and the planner's base, every round's
# yardstick); rule_tuned: configs/rule.toml's tuned rule (docs/learning.md, "The best hand rule");
# planner: the look-ahead with its defaults (base "rule", margin 0: every round's ceiling);
# teacher: the look-ahead with the CLI default teacher's options (configs/proposed.toml's
# [model.planner]: since round 9 base "rule_tuned", margin 0.1), the ceiling the learners clone

CANDIDATES = ROUND2
BASELINE: str | None = None
TUNING_SEEDS = (0, 1, 2)  # (a round's own in ROUND_TUNING_SEEDS)
COLLAPSE = 2.0  # a seed more than this far below the tuned rule on its episodes has collapsed


def learner_config(rnd: int, scheme: str, candidate: str, drive: str, updates: int):
    from qmarl.config import load_config

    sets = [*candidate_sets(rnd, scheme, candidate), f'env.drive="{drive}"']
    return apply_overrides(
        load_config(f"configs/{scheme}.toml"), [*sets, f"train.updates={updates}"]
    )


def task(args) -> dict:
    """Train (learners) and evaluate one (scheme, candidate, seed); write its JSON."""
    scheme, candidate, seed, drive, updates, episodes, path, rnd = args
    from qmarl.runtime import configure_torch

    configure_torch()
    from qmarl.cli.common import env_factory, resolve_env
    from qmarl.config import TrainConfig, load_config
    from qmarl.learn.trainer import Trainer, build_models
    from qmarl.run.envpool import env_sizes
    from qmarl.run.evaluate import evaluate_policy

    t0 = time.perf_counter()
    res = {"scheme": scheme, "candidate": candidate, "seed": seed, "drive": drive}
    res["episodes"] = episodes
    if scheme in LEARNERS:
        cfg = learner_config(rnd, scheme, candidate, drive, updates)
        cfg.seed = seed
        if cfg.teacher != "none":  # the teacher's episodes (and DAgger's) count in the budget
            teacher_episodes = cfg.demonstration_episodes  # (as each round had them)
            cfg.updates -= (cfg.teacher_episodes + cfg.teacher_dagger) // cfg.envs
            cfg.teacher_episodes = teacher_episodes  # (DAgger's share leaves the teacher's as is)
            cfg.teacher_demos = str(
                demos_path(Path(path).parents[2], drive, seed, *teacher_key(cfg))
            )
            cfg.teacher_workers = 1
        cfg = resolve_env(cfg)
        lines: list[str] = []
        trainer = Trainer(cfg, env_factory(cfg), out=path, log=lines.append, progress=False)
        rows = trainer.train(force=True)
        res["curve"] = [r["total_reward"] for r in rows]
        res["teacher"] = [x for x in lines if x.startswith("teacher")]
        actor, modes = trainer.actor, ("greedy", "sampled")
    else:
        if scheme == "rule_tuned":
            cfg = apply_overrides(load_config("configs/rule.toml"), [f'env.drive="{drive}"'])
            cfg.seed = seed
            cfg = resolve_env(cfg)
        elif scheme == "teacher":
            model = {"planner": dict(load_config("configs/proposed.toml").model["planner"])}
            cfg = TrainConfig(scheme="planner", env={"drive": drive}, seed=seed, model=model)
            cfg = resolve_env(cfg)
        else:
            cfg = resolve_env(TrainConfig(scheme=scheme, env={"drive": drive}, seed=seed))
        probe = env_factory(cfg)()
        actor, _, _ = build_models(cfg, env_sizes(probe))
        probe.close()
        # the random walk samples in both modes; rule and planner choose one action either way
        modes = ("greedy",)
    res["train_wall_s"] = time.perf_counter() - t0
    for mode in modes:
        eps = evaluate_policy(actor, env_factory(cfg), episodes, seed=seed, greedy=mode == "greedy")
        res[mode] = float(np.mean([e["total_reward"] for e in eps]))
        res[f"{mode}_table4"] = {
            k: float(np.mean([e[k] for e in eps]))
            for k in ("warehouse_underflow", "amr_overflow", "amr_underflow", "processing_time")
        }
    if "sampled" not in res:
        res["sampled"], res["sampled_table4"] = res["greedy"], res["greedy_table4"]
    res["wall_s"] = time.perf_counter() - t0
    Path(path).mkdir(parents=True, exist_ok=True)
    tmp = Path(path, "result.json.tmp")
    tmp.write_text(json.dumps(res))
    tmp.replace(Path(path, "result.json"))
    return res


def teacher_key(cfg) -> tuple[str, float, int, int]:
    """The teacher's options a round varies: the planner's base policy, its margin, its sampled
    futures and the episodes it plays."""
    planner = cfg.model.get("planner", {})
    return (
        planner.get("base", "rule"),
        float(planner.get("margin", 0.0)),
        int(planner.get("samples", 2)),
        cfg.demonstration_episodes,
    )


def demos_path(
    out: Path,
    drive: str,
    seed: int,
    base: str = "rule",
    margin: float = 0.0,
    samples: int = 2,
    episodes: int = 50,
) -> Path:
    """The teacher's demonstrations of one (factory, seed, planner's base policy, margin,
    sampled futures, episodes), shared by every scheme's run."""
    name = f"{drive}_s{seed}" + ("" if base == "rule" else f"_{base}")
    name += f"_m{margin:g}" if margin else ""
    name += f"_k{samples}" if samples != 2 else ""
    name += f"_e{episodes}" if episodes != 50 else ""
    return out / "teacher" / (name + ".npz")


def play_teacher(args) -> str:
    """Play (or find) the teacher's demonstrations of one seed; the training tasks read them."""
    drive, seed, path, base, margin, samples, episodes = args
    from qmarl.runtime import configure_torch

    configure_torch()
    from qmarl.cli.common import env_factory, resolve_env
    from qmarl.config import load_config
    from qmarl.learn.teacher import demonstrations

    sets = [f'env.drive="{drive}"', *TEACHER, f'model.planner.base="{base}"']
    sets += [f"model.planner.margin={margin!r}", f"model.planner.samples={samples}"]
    sets.append(f"train.teacher_episodes={episodes}")
    cfg = apply_overrides(load_config("configs/proposed.toml"), sets)
    cfg.seed, cfg.teacher_demos = seed, path
    cfg.teacher_workers = 1  # a pool worker has no children (the same demonstrations either way)
    cfg = resolve_env(cfg)
    demos = demonstrations(cfg, env_factory(cfg), path, log=lambda *a: None)
    return (
        f"teacher   {drive} s{seed} ({base}, margin {margin:g}, {samples} futures, {episodes} "
        f"episodes): {len(demos.actions)} decisions, mean {demos.returns.mean():.1f}"
    )


def results(out: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(out.glob("*/*/s*/result.json"))]


def mean_ci(values: list[float]) -> tuple[float, float]:
    from qmarl.reproduce import confidence_interval

    return confidence_interval(values)


def choose(out: Path) -> dict[str, str]:
    """Each learner's candidate with the best mean of greedy and sampled on the tuning seeds."""
    best: dict[str, tuple[float, str]] = {}
    for r in results(out):
        if r["seed"] not in TUNING_SEEDS or r["scheme"] not in LEARNERS:
            continue
        if r["candidate"] not in CANDIDATES:  # (a later round's candidate)
            continue
        best.setdefault(r["scheme"], {}).setdefault(r["candidate"], []).append(
            (r["greedy"] + r["sampled"]) / 2
        )
    return {s: max(c, key=lambda k: np.mean(c[k])) for s, c in best.items() if c}  # type: ignore[arg-type]


def paired_to(rs: list[dict], of: dict[int, float]) -> str:
    """``rs`` minus a reference on the same seeds' held-out episodes (greedy / sampled)."""
    if not (all(r["seed"] in of for r in rs) and len(rs) > 1):
        return ""
    return " / ".join(
        "{:+.1f} +- {:.1f}".format(*mean_ci([r[m] - of[r["seed"]] for r in rs]))
        for m in ("greedy", "sampled")
    )


def table(out: Path, seeds: tuple[int, ...]) -> str:
    rows = [r for r in results(out) if r["seed"] in seeds]
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        groups.setdefault((r["scheme"], r["candidate"]), []).append(r)
    ref = {
        s: np.mean([r["greedy"] for r in rs]) for (s, _), rs in groups.items() if s in REFERENCES
    }
    rule_of = {r["seed"]: r["greedy"] for r in rows if r["scheme"] == "rule"}
    tuned_of = {r["seed"]: r["greedy"] for r in rows if r["scheme"] == "rule_tuned"}
    teacher_of = {r["seed"]: r["greedy"] for r in rows if r["scheme"] == "teacher"}
    lines = [
        "| scheme | candidate | seeds | greedy | sampled | normalised to rule (g / s) | "
        "fraction to planner (g / s) | minus rule, paired (g / s) | "
        "minus tuned rule, paired (g / s) | minus teacher, paired (g / s) | "
        f"warehouse underflow kg (g) | seeds > {COLLAPSE:g} below the tuned rule (g / s) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for (scheme, cand), rs in sorted(groups.items()):
        cells = []
        for mode in ("greedy", "sampled"):
            m, h = mean_ci([r[mode] for r in rs])
            cells.append(f"{m:.1f} +- {h:.1f}")
        norm = frac = ""
        if "comp4" in ref and "rule" in ref:
            r4, rr = ref["comp4"], ref["rule"]
            norm = " / ".join(
                f"{(np.mean([r[m] for r in rs]) - r4) / (rr - r4):.2f}"
                for m in ("greedy", "sampled")
            )
        if "comp4" in ref and "planner" in ref:
            r4, rp = ref["comp4"], ref["planner"]
            frac = " / ".join(
                f"{(np.mean([r[m] for r in rs]) - r4) / (rp - r4):.2f}"
                for m in ("greedy", "sampled")
            )
        paired = ""
        if all(r["seed"] in rule_of for r in rs) and len(rs) > 1:
            # the same held-out episodes as the rule's on each seed: the difference per seed
            paired = " / ".join(
                "{:+.1f} +- {:.1f}".format(*mean_ci([r[m] - rule_of[r["seed"]] for r in rs]))
                for m in ("greedy", "sampled")
            )
        if BASELINE and scheme in LEARNERS:
            base = {
                r["seed"]: r
                for (s, c), b in groups.items()
                if (s, c) == (scheme, BASELINE)
                for r in b
            }
            if cand != BASELINE and all(r["seed"] in base for r in rs) and len(rs) > 1:
                # the same held-out episodes as the baseline's: mean of greedy and sampled
                paired += " ; minus {}, paired (mean of g and s): {:+.1f} +- {:.1f}".format(
                    BASELINE,
                    *mean_ci(
                        [
                            (
                                r["greedy"]
                                + r["sampled"]
                                - base[r["seed"]]["greedy"]
                                - base[r["seed"]]["sampled"]
                            )
                            / 2
                            for r in rs
                        ]
                    ),
                )
        tuned, teach = (paired_to(rs, of) for of in (tuned_of, teacher_of))
        under = np.mean([r["greedy_table4"]["warehouse_underflow"] for r in rs])
        seeds_txt = ",".join(str(r["seed"]) for r in sorted(rs, key=lambda r: r["seed"]))
        collapsed = ""
        if all(r["seed"] in tuned_of for r in rs) and scheme in LEARNERS:
            collapsed = " / ".join(
                str(sum(r[m] - tuned_of[r["seed"]] < -COLLAPSE for r in rs))
                for m in ("greedy", "sampled")
            )
        lines.append(
            f"| {scheme} | {cand} | {seeds_txt} | {cells[0]} | {cells[1]} | {norm} | {frac} | "
            f"{paired} | {tuned} | {teach} | {under:.0f} | {collapsed} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("phase", choices=("tune", "final", "table", "teach"))
    p.add_argument("--drive", default="abstract", choices=("abstract", "planar", "wheels"))
    p.add_argument("--out", required=True)
    p.add_argument("--updates", type=int, default=500, help="x 2 environments = episodes")
    p.add_argument("--episodes", type=int, default=None, help="held-out episodes per seed/mode")
    p.add_argument(
        "--planner-episodes", type=int, default=None, help="the planner's (default --episodes)"
    )
    p.add_argument("--schemes", default=",".join(LEARNERS + REFERENCES))
    p.add_argument("--seeds", default=None, help="a subset of the phase's seeds, e.g. 30,31,32")
    p.add_argument("--candidates", default=None, help="tune: a subset, e.g. teach3,scale3")
    p.add_argument("--choose", action="append", default=[], help="scheme=candidate")
    p.add_argument("--choose-from", default=None, help="another --out whose tuning decides")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--round", type=int, default=2, choices=sorted(ROUNDS))
    args = p.parse_args(argv)
    global CANDIDATES, BASELINE, TUNING_SEEDS
    CANDIDATES, final_seeds = ROUNDS[args.round]
    BASELINE = BASELINES.get(args.round)
    TUNING_SEEDS = ROUND_TUNING_SEEDS.get(args.round, TUNING_SEEDS)
    import factory3d  # noqa: F401  (GL backend before mujoco)

    out = Path(args.out)
    schemes = args.schemes.split(",")
    if args.phase == "table":
        for name, seeds in (("tuning", TUNING_SEEDS), ("final", final_seeds)):
            print(f"## {name} seeds {seeds}\n\n{table(out, seeds)}\n")
        return 0
    seeds = {"tune": TUNING_SEEDS, "final": final_seeds}.get(args.phase, TUNING_SEEDS + final_seeds)
    if args.seeds:
        subset = tuple(int(x) for x in args.seeds.split(","))
        if not set(subset) <= set(seeds):  # (teach: the tuning and the final seeds)
            raise SystemExit(f"--seeds {args.seeds}: the {args.phase} seeds are {seeds}")
        seeds = subset
    episodes = args.episodes or (50 if args.phase == "tune" else 100)
    chosen = choose(Path(args.choose_from) if args.choose_from else out)
    chosen |= dict(c.split("=") for c in args.choose)
    tasks = []
    for scheme in schemes:
        if scheme in LEARNERS:
            cands = [chosen.get(scheme, "tuned")] if args.phase == "final" else list(CANDIDATES)
            if args.phase != "final" and args.candidates:
                cands = [c for c in cands if c in args.candidates.split(",")]
        else:
            cands = ["reference"]
        for cand in cands:
            for seed in seeds:
                path = out / scheme / cand / f"s{seed}"
                if not (path / "result.json").exists():
                    n = episodes
                    if scheme in ("planner", "teacher") and args.planner_episodes:
                        n = args.planner_episodes
                    task_args = (scheme, cand, seed, args.drive, args.updates, n, str(path))
                    tasks.append((*task_args, args.round))
    print(f"{len(tasks)} task(s) to run; chosen: {chosen}", flush=True)
    # the planner's evaluations are the longest tasks: start them first
    tasks.sort(key=lambda t: t[0] not in ("planner", "teacher"))
    teach = set()
    for t in tasks:
        if t[0] in LEARNERS:
            cfg = learner_config(args.round, t[0], t[1], args.drive, args.updates)
            if cfg.teacher != "none":
                key = teacher_key(cfg)
                teach.add((args.drive, t[2], str(demos_path(out, args.drive, t[2], *key)), *key))
    if args.phase == "teach":  # only the demonstrations (e.g. while the learner's code changes)
        tasks = []
    with mp.get_context("spawn").Pool(args.workers) as pool:
        for line in pool.imap_unordered(
            play_teacher, sorted(teach)
        ):  # before the runs that read them
            print(line, flush=True)
        for r in pool.imap_unordered(task, tasks):
            print(
                f"{r['scheme']:9s} {r['candidate']:9s} s{r['seed']:<3d} greedy {r['greedy']:7.1f}"
                f" sampled {r['sampled']:7.1f} ({r['wall_s']:.0f} s)",
                flush=True,
            )
    print(table(out, seeds))
    return 0


if __name__ == "__main__":
    sys.exit(main())
