"""``qmarl evaluate``: a trained run's Table IV metrics, greedy and sampled.

Greedy (argmax of pi) is the paper's protocol; sampled play draws each action from pi, which
is how the policy was trained. Both are reported and labelled: a shared actor whose greedy
play herds (every AMR the same action) shows up as greedy far below sampled.
"""

from __future__ import annotations

import argparse
import json

from qmarl.cli.common import add_physics_cache_flag, physics_cache_kwargs, sizes_of_env
from qmarl.errors import QmarlError
from qmarl.metrics import REPORT_LABELS as LABELS


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="evaluate a trained run, greedy and sampled (Table IV)")
    p.add_argument(
        "run_dir",
        nargs="+",
        help="a run directory written by qmarl train; several (the same scheme trained on several "
        "seeds): each run on the same episodes, then their mean with a 95 %% confidence interval",
    )
    p.add_argument("--episodes", type=int, default=100, help="evaluation episodes (default 100)")
    p.add_argument(
        "--scenario",
        default=None,
        help="evaluate on another floor plan (a name or an MJCF path) with the same numbers of "
        "AMRs and warehouses as the run's (default: the run's own)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument(
        "--mode",
        choices=["both", "greedy", "sampled"],
        default="both",
        help="greedy (argmax, the paper's protocol), sampled, or both (default)",
    )
    p.add_argument(
        "--policy-url", default=None, help="fetch every action from a qmarl serve server"
    )
    p.add_argument("--token-file", default=None, help="bearer token for --policy-url")
    p.add_argument(
        "--tls-ca",
        default=None,
        help="CA certificates (PEM) that sign an https --policy-url's certificate (a self-signed "
        "one: the certificate itself); default: the system's",
    )
    p.add_argument(
        "--noise",
        default=None,
        help="run the quantum actor on a noisy device: a preset (none, low, nisq) or rates "
        "(p1=1e-3,p2=1e-2,t1=1e-4,t2=8e-5,gate_time_1q=5e-8,gate_time_2q=4e-7,readout=0.02)",
    )
    p.add_argument(
        "--shots", type=int, default=None, help="estimate the actor's readout from N shots"
    )
    add_physics_cache_flag(p)
    from qmarl.cli.vda5050 import add_vda5050_flags

    add_vda5050_flags(p)
    p.set_defaults(run=run)


def evaluate_run(
    run_dir: str,
    episodes: int,
    seed: int,
    device: str = "cpu",
    progress: bool = True,
    policy_url: str | None = None,
    token: str | None = None,
    modes: tuple[str, ...] = ("greedy", "sampled"),
    noise: str | None = None,
    shots: int | None = None,
    tls_ca: str | None = None,
    scenario: str | None = None,
    **env_kwargs,
) -> dict:
    """Evaluate ``run_dir``; ``metrics`` holds the first mode's summary, ``by_mode`` all.
    ``noise`` and ``shots`` put a quantum actor on a noisy device for this evaluation only;
    ``scenario`` plays the policy on another floor plan of the same fleet and warehouses."""
    from qmarl.cli.common import env_factory
    from qmarl.run.evaluate import evaluate_policy, load_policy, summarize

    sizes_of = sizes_of_env(**env_kwargs)

    cfg, actor = load_policy(run_dir, sizes_of=sizes_of, device=device)
    device_info = _on_device(actor, cfg.scheme, noise, shots)
    if scenario is not None:
        cfg = on_scenario(cfg, scenario, sizes_of)
    env_fn = env_factory(cfg, **env_kwargs)
    act_fn = remote_actions(policy_url, token, env_fn, tls_ca) if policy_url else None
    if act_fn is not None:
        modes = ("greedy",)  # the policy server answers greedy actions
    by_mode = {
        mode: summarize(
            evaluate_policy(
                actor,
                env_fn,
                episodes,
                seed,
                greedy=mode == "greedy",
                device=device,
                progress=progress,
                act_fn=act_fn,
            )
        )
        for mode in modes
    }
    return {
        "run": str(run_dir),
        "policy": policy_url or "in-process",
        "scheme": cfg.scheme,
        "scenario": cfg.scenario,
        "episodes": episodes,
        "modes": list(modes),
        "device": device_info,
        "metrics": by_mode[modes[0]],
        "by_mode": by_mode,
    }


def on_scenario(cfg, scenario: str, sizes_of):
    """``cfg`` with its floor plan replaced by ``scenario``: the plan's own constants (its
    capacities, stations, geometry) and the run's settings otherwise. A plan with another
    number of AMRs or warehouses (another observation or action size) is refused in one line."""
    import copy

    own = sizes_of(cfg)
    other = copy.deepcopy(cfg)
    other.env = dict(cfg.env) | {"scenario": scenario}
    theirs = sizes_of(other)  # (a plan that fails to load: its own one-line error)
    if theirs != own:
        raise QmarlError(
            f"--scenario {scenario}: its AMRs and warehouses give {theirs[0]} agents, "
            f"{theirs[1]} observations and {theirs[3]} actions; the run's plan ({cfg.scenario}) "
            f"gives {own[0]}, {own[1]} and {own[3]}: a policy plays only a plan with as many AMRs "
            "and warehouses as its own"
        )
    return other


def _on_device(actor, scheme: str, noise: str | None, shots: int | None) -> dict:
    """Put ``actor``'s circuit on the device of ``noise`` and ``shots`` (the run's own device
    when both are None); returns what it runs on."""
    vqc = getattr(actor, "vqc", None)
    if (noise is not None or shots is not None) and vqc is None:
        raise QmarlError(f"--noise and --shots need a quantum actor; {scheme}'s is classical")
    if vqc is None:
        return {"noise": None, "shots": None}
    if noise is not None:
        from qmarl.quantum.noise import NoiseModel

        try:
            model = NoiseModel.parse(noise)
        except ValueError as exc:
            raise QmarlError(f"--noise {noise!r}: {exc}") from None
        vqc.noise = None if model.is_noiseless else model
    if shots is not None:
        if shots < 1:
            raise QmarlError(f"--shots must be >= 1, got {shots}")
        vqc.shots = shots
    model = vqc.noise
    return {"noise": None if model is None else vars(model), "shots": vqc.shots}


def remote_actions(url: str, token: str | None, env_fn, tls_ca: str | None = None):
    """The act function of a policy server, checked to answer and to fit the environment.

    A dead server, a refused token or a policy of another observation size is a one-line
    :class:`QmarlError` before the first episode, not a silent in-process evaluation.
    """
    from qmarl.serve.client import PolicyClient

    client = PolicyClient(url, token, cafile=tls_ca)
    meta = client.policy()  # raises QmarlError: cannot reach / HTTP 401
    env = env_fn()
    try:
        agent = env.possible_agents[0]
        obs_dim, n_actions = env.observation_space(agent).shape[0], env.action_space(agent).n
    finally:
        env.close()
    served = (meta.get("observation_dim"), meta.get("actions"))
    if served != (obs_dim, n_actions):
        raise QmarlError(
            f"{url}: the served policy takes {served[0]} observations and {served[1]} actions, "
            f"this evaluation needs {obs_dim} and {n_actions}"
        )
    return client.actions


def print_table(result: dict) -> None:
    where = "" if result["policy"] == "in-process" else f", actions from {result['policy']}"
    modes = result["modes"]
    dev = result.get("device") or {}
    if dev.get("noise") or dev.get("shots"):
        noise = ", ".join(
            f"{k}={v:g}" if isinstance(v, int | float) else f"{k}={v}"
            for k, v in (dev["noise"] or {}).items()
            if v
        )
        where += f", device: noise {noise or 'none'}, shots {dev['shots'] or 'exact'}"
    print(f"{result['scheme']} on {result['scenario']}: {result['episodes']} episodes{where}")
    head = "".join(f" {m + ' mean':>14s} {'std':>8s}" for m in modes)
    print(f"  {'metric':42s}{head}")
    for key, label in LABELS.items():
        cells = "".join(
            f" {result['by_mode'][m][key]['mean']:14.2f} {result['by_mode'][m][key]['std']:8.2f}"
            for m in modes
        )
        print(f"  {label:42s}{cells}")


def run(args: argparse.Namespace) -> int:
    if args.token_file and not args.policy_url:
        raise QmarlError("--token-file needs --policy-url")
    if args.tls_ca and not args.policy_url:
        raise QmarlError("--tls-ca needs --policy-url")
    if args.episodes < 1:
        raise QmarlError(f"--episodes must be >= 1, got {args.episodes}")
    runs, args.run_dir = args.run_dir, args.run_dir[0]
    if len(runs) > 1:
        if args.vda5050 or args.link or args.policy_url:
            raise QmarlError("several runs are evaluated in process only (no --vda5050, --link, "
                             "--policy-url)")  # fmt: skip
        return _run_seeds(args, runs)
    if args.vda5050 or args.link:
        from qmarl.cli.vda5050 import run_vda5050

        return run_vda5050(args, print_table)
    result = _evaluate_args(args, args.run_dir)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print_table(result)
    return 0


def _evaluate_args(args: argparse.Namespace, run_dir: str) -> dict:
    from qmarl.cli.serve import read_token

    return evaluate_run(
        run_dir,
        args.episodes,
        args.seed,
        args.device,
        progress=not args.json,
        policy_url=args.policy_url,
        token=read_token(args.token_file),
        modes=("greedy", "sampled") if args.mode == "both" else (args.mode,),
        noise=args.noise,
        shots=args.shots,
        tls_ca=args.tls_ca,
        scenario=args.scenario,
        **physics_cache_kwargs(args),
    )


def seeds_summary(results: list[dict]) -> dict:
    """Per mode, the runs' mean total rewards and their mean with the half-width of a 95 %
    Student-t confidence interval (nan for one run)."""
    from qmarl.reproduce import confidence_interval

    summary = {}
    for mode in results[0]["modes"]:
        means = [r["by_mode"][mode]["total_reward"]["mean"] for r in results]
        mean, half = confidence_interval(means)
        summary[mode] = {"runs": means, "mean": mean, "ci95": half}
    return summary


def _run_seeds(args: argparse.Namespace, runs: list[str]) -> int:
    """Several runs of one scheme on one plan, each on the same evaluation episodes."""
    from qmarl.run.evaluate import load_policy

    kinds = {(cfg.scheme, cfg.scenario) for cfg, _ in map(load_policy, runs)}
    if len(kinds) > 1:
        raise QmarlError(
            "several runs must be one scheme on one floor plan, got "
            + ", ".join(f"{s} on {p}" for s, p in sorted(kinds))
        )
    results = [_evaluate_args(args, run) for run in runs]
    summary = seeds_summary(results)
    if args.json:
        print(json.dumps({"runs": results, "summary": summary}, indent=2))
        return 0
    first = results[0]
    print(
        f"{first['scheme']} on {first['scenario']}: {len(runs)} runs, {args.episodes} episodes "
        f"each (the same episodes: seed {args.seed}), total reward"
    )
    modes = first["modes"]
    print(f"  {'run':48s}" + "".join(f" {m + ' mean':>14s}" for m in modes))
    for run, r in zip(runs, results, strict=True):
        cells = "".join(f" {r['by_mode'][m]['total_reward']['mean']:14.2f}" for m in modes)
        print(f"  {run:48s}{cells}")
    cells = "".join(
        f" {summary[m]['mean']:8.2f} +- {summary[m]['ci95']:4.2f}".rjust(15) for m in modes
    )
    print(f"  {'mean, 95 % CI over the runs':48s}{cells}")
    return 0
