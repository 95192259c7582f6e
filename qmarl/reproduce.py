"""Reproduce the paper's evidence on our physics factory: Table IV, Fig. 4, Fig. 5, Fig. 6.

Every (scheme, seed) training is its own run directory under ``OUT/runs`` (config, metrics,
checkpoint, evaluation); a task skips what is finished and resumes what is not, so re-running
the same command on the same ``--out`` loses nothing and recomputes nothing. Tasks run on a
local process pool or as Ray tasks; results depend only on the seeds. The environment comes
from ``env_fn(cfg, **overrides)``, supplied by the CLI (the learner never imports the factory).
"""

from __future__ import annotations

import json
import math
import platform
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from qmarl.config import TrainConfig
from qmarl.errors import QmarlError
from qmarl.io import atomic_write_text
from qmarl.metrics import TABLE4_LABELS

__all__ = ["PAPER_TABLE4", "PROFILES", "Profile", "confidence_interval", "reproduce"]

SCHEME_ORDER = ("proposed", "comp1", "comp2", "comp3", "comp4")
EXPERIMENTS = ("table4", "fig4", "fig5", "fig6")
METRIC_LABELS = TABLE4_LABELS
# The paper's Table IV (their environment, not ours): proposed, comp1, comp2, comp3, comp4
PAPER_TABLE4 = {
    "amr_load": (6.0, 2.9, 9.3, 2.9, 2.6),
    "warehouse_load": (511, 88, 87, 244, 87),
    "amr_overflow": (81, 101, 224, 131, 103),
    "warehouse_overflow": (2.6, 0, 0, 5.1, 0),
    "amr_underflow": (77, 106, 227, 136, 100),
    "warehouse_underflow": (371, 628, 630, 493, 579),
    "precision": (92.1, 90.8, 90.8, 92.2, 89.3),
    "processing_time": (292, 294, 255, 371, 253),
}
# two-sided 95 % Student t quantiles by degrees of freedom
T975 = {
    1: 12.706,
    2: 4.303,
    3: 3.182,
    4: 2.776,
    5: 2.571,
    6: 2.447,
    7: 2.365,
    8: 2.306,
    9: 2.262,
    10: 2.228,
}


@dataclass(frozen=True)
class Profile:
    """Budgets of one reproduction."""

    seeds: int
    episodes: int
    eval_episodes: int
    fig5_runs: int
    fig6_steps: int
    fig6_seeds: int
    rounds: int = 0  # rounds per episode (0: the scenario's)


PROFILES = {
    "quick": Profile(
        seeds=2, episodes=3, eval_episodes=2, fig5_runs=2, fig6_steps=150, fig6_seeds=3
    ),
    "paper": Profile(
        seeds=3, episodes=1000, eval_episodes=100, fig5_runs=100, fig6_steps=300, fig6_seeds=5
    ),
}


def confidence_interval(values) -> tuple[float, float]:
    """Mean and half-width of the 95 % Student-t confidence interval (nan for one value)."""
    v = np.asarray(values, float)
    if len(v) < 2:
        return float(v.mean()), float("nan")
    t = T975.get(len(v) - 1, 1.96)
    return float(v.mean()), float(t * v.std(ddof=1) / math.sqrt(len(v)))


# -- tasks (module level: they run in other processes) -----------------------------------------
def train_and_evaluate(cfg_dict: dict, run_dir: str, eval_episodes: int, env_fn: Callable) -> dict:
    """Train (or resume, or skip) one run and evaluate it greedily; returns its evaluation."""
    import torch

    from qmarl.ctde import Trainer
    from qmarl.evaluate import evaluate_policy, load_policy, summarize
    from qmarl.runlog import RunDir

    torch.set_num_threads(1)
    cfg = TrainConfig.from_dict(cfg_dict, run_dir)
    run = RunDir(run_dir)
    done_file = run.path / "evaluation.json"
    if done_file.exists():
        return json.loads(done_file.read_text())
    resume = run.checkpoint.exists()
    if resume:
        state = run.load_checkpoint()
        finished = int(state["episode"]) >= cfg.episodes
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


def robustness_run(run_dir: str, runs: int, env_fn: Callable, options: dict) -> dict:
    """Fig. 5: the trained proposed policy over 60 rounds in four phases of input precision."""
    import torch

    from qmarl.ctde import Policy
    from qmarl.envpool import EnvPool
    from qmarl.evaluate import load_policy

    torch.set_num_threads(1)
    cfg, actor = load_policy(run_dir)
    cfg.env = cfg.env | {"episode_rounds": 60}
    policy = Policy(actor)
    precision, qc = [], []
    with EnvPool(env_fn(cfg), 1, 0) as pool:
        for r in range(runs):
            obs, _ = pool.reset([9_000_000 + r], options=options)
            done, p_run, q_run = np.zeros(1, bool), [], []
            while not done.all():
                actions = policy.act(obs.reshape(-1, pool.obs_dim), greedy=True)
                obs, _, _, done, infos = pool.step(actions.reshape(1, -1))
                p_run.append(infos[0]["factory"]["precision"])
                q_run.append(infos[0]["factory"]["qc_requests"] / pool.n_agents)
            precision.append(p_run)
            qc.append(q_run)
    return {"precision": precision, "qc_rate": qc}


def encoding_run(encoding: str, seed: int, steps: int) -> list[float]:
    import torch

    from qmarl.encoding_experiment import run_encoding_experiment

    torch.set_num_threads(1)
    return run_encoding_experiment(encoding, seed, steps)


# -- backends -----------------------------------------------------------------------------------
class LocalBackend:
    def __init__(self, workers: int):
        import multiprocessing as mp

        self.pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"))

    def map(self, fn, calls: list[tuple]) -> list:
        futures = [self.pool.submit(fn, *args) for args in calls]
        return [f.result() for f in futures]

    def close(self):
        self.pool.shutdown(wait=True, cancel_futures=True)


class RayBackend:
    """Ray tasks, one per run; a local Ray instance (its files in the user's temp dir, removed
    afterwards: Unix socket paths must stay short) unless ``address`` names a cluster."""

    def __init__(self, workers: int, address: str | None):
        try:
            import ray
        except ImportError:
            raise QmarlError(
                "the ray backend needs Ray: pip install 'qmarl-factory[distributed]'"
            ) from None
        import tempfile

        self.ray, self.temp_dir = ray, None
        if address:
            ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
        else:
            self.temp_dir = tempfile.mkdtemp(prefix="qmarl-ray-")
            ray.init(
                num_cpus=workers,
                include_dashboard=False,
                ignore_reinit_error=True,
                log_to_driver=False,
                _temp_dir=self.temp_dir,
            )

    def map(self, fn, calls: list[tuple]) -> list:
        remote = self.ray.remote(num_cpus=1)(fn)
        return self.ray.get([remote.remote(*args) for args in calls])

    def close(self):
        import shutil

        self.ray.shutdown()
        if self.temp_dir:
            shutil.rmtree(self.temp_dir, ignore_errors=True)


# -- the reproduction ----------------------------------------------------------------------------
def reproduce(
    out: str | Path,
    env_fn: Callable,
    fig5_options: dict,
    profile: str = "quick",
    seeds: int | None = None,
    episodes: int | None = None,
    experiments: tuple[str, ...] = EXPERIMENTS,
    backend: str = "local",
    workers: int = 2,
    ray_address: str | None = None,
    base: TrainConfig | None = None,
    rounds: int | None = None,
    eval_episodes: int | None = None,
    fig5_runs: int | None = None,
    command: str = "",
    versions: dict | None = None,
    log: Callable = print,
) -> dict:
    """Run the requested experiments into ``out``; returns the results dictionary."""
    if profile not in PROFILES:
        raise QmarlError(f"unknown profile {profile!r}; choose quick or paper")
    unknown = [e for e in experiments if e not in EXPERIMENTS]
    if unknown:
        raise QmarlError(f"unknown experiment {unknown[0]!r}; choose from {', '.join(EXPERIMENTS)}")
    prof = PROFILES[profile]
    seeds = seeds or prof.seeds
    episodes = episodes or prof.episodes
    eval_episodes = eval_episodes or prof.eval_episodes
    rounds = rounds if rounds is not None else prof.rounds
    fig5_runs = fig5_runs or prof.fig5_runs
    out = Path(out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    start = time.time()
    runner = (
        RayBackend(workers, ray_address)
        if backend == "ray"
        else LocalBackend(workers)
        if backend == "local"
        else None
    )
    if runner is None:
        raise QmarlError(f"unknown backend {backend!r}; choose local or ray")
    base = base or TrainConfig()
    results: dict = {
        "profile": profile,
        "seeds": seeds,
        "episodes": episodes,
        "eval_episodes": eval_episodes,
        "rounds": rounds,
        "backend": backend,
        "experiments": list(experiments),
    }
    try:
        need_runs = {"table4", "fig4", "fig5"} & set(experiments)
        if need_runs:
            schemes = SCHEME_ORDER if {"table4", "fig4"} & set(experiments) else ("proposed",)
            calls = []
            for scheme in schemes:
                for seed in range(seeds):
                    cfg = TrainConfig(
                        **(
                            vars(base)
                            | {
                                "scheme": scheme,
                                "seed": seed,
                                "episodes": episodes,
                                "env": base.env | ({"episode_rounds": rounds} if rounds else {}),
                            }
                        )
                    )
                    calls.append(
                        (
                            vars(cfg.validate()),
                            str(out / "runs" / f"{scheme}_s{seed}"),
                            eval_episodes,
                            env_fn,
                        )
                    )
            log(
                f"training and evaluating {len(calls)} runs on the {backend} backend ({workers} workers)"
            )
            evals = runner.map(train_and_evaluate, calls)
            results["runs"] = [
                {"scheme": e["scheme"], "seed": e["seed"], "summary": e["summary"]} for e in evals
            ]
            results["table4"] = _table4(evals)
        if "fig5" in experiments:
            key = {"runs": fig5_runs, "seeds": seeds, "episodes": episodes, "rounds": rounds}
            fig5 = _cached(out / "fig5.json", key)
            if fig5 is None:
                log("robustness experiment (Fig. 5)")
                call = (str(out / "runs" / "proposed_s0"), fig5_runs, env_fn, fig5_options)
                fig5 = _fig5_summary(runner.map(robustness_run, [call])[0])
                _store(out / "fig5.json", key, fig5)
            results["fig5"] = fig5
        if "fig6" in experiments:
            key = {"steps": prof.fig6_steps, "seeds": prof.fig6_seeds}
            fig6 = _cached(out / "fig6.json", key)
            if fig6 is None:
                log("state-encoding mini-experiment (Fig. 6)")
                calls = [
                    (e, s, prof.fig6_steps)
                    for e in ("angle", "dense2", "dense4")
                    for s in range(prof.fig6_seeds)
                ]
                curves = runner.map(encoding_run, calls)
                by_enc: dict[str, list] = {}
                for (e, _, _), c in zip(calls, curves, strict=True):
                    by_enc.setdefault(e, []).append(c)
                from qmarl.encoding_experiment import summary

                fig6 = {"curves": by_enc, "final": summary(by_enc)}
                _store(out / "fig6.json", key, fig6)
            results["fig6"] = fig6
    finally:
        runner.close()
    results["wall_time_s"] = time.time() - start
    results["versions"] = _versions() | (versions or {})
    results["command"] = command
    _figures(out, results)
    atomic_write_text(
        out / "results.json",
        json.dumps(_without_wall(results) | {"wall_time_s": results["wall_time_s"]}, indent=1),
    )
    atomic_write_text(out / "report.md", _report(results))
    return results


def _cached(path: Path, key: dict):
    """A finished experiment's result, if it was computed with the same budgets."""
    if path.exists():
        data = json.loads(path.read_text())
        if data.get("key") == key:
            return data["result"]
    return None


def _store(path: Path, key: dict, result) -> None:
    atomic_write_text(path, json.dumps({"key": key, "result": result}))


def _without_wall(results: dict) -> dict:
    return {k: v for k, v in results.items() if k != "wall_time_s"}


def _table4(evals: list[dict]) -> dict:
    table = {}
    for scheme in SCHEME_ORDER:
        rows = [e for e in evals if e["scheme"] == scheme]
        if not rows:
            continue
        table[scheme] = {}
        for key in ["total_reward", *METRIC_LABELS]:
            mean, half = confidence_interval([r["summary"][key]["mean"] for r in rows])
            table[scheme][key] = {"mean": mean, "ci95": half}
    return table


def _fig5_summary(fig5: dict) -> dict:
    p = np.asarray(fig5["precision"])
    q = np.asarray(fig5["qc_rate"])
    phases = [(0, 15), (15, 30), (30, 45), (45, 60)]
    return {
        "precision_per_round": p.mean(axis=0).tolist(),
        "qc_rate_per_round": q.mean(axis=0).tolist(),
        "phase_precision": [float(p[:, a:b].mean()) for a, b in phases],
        "phase_qc_rate": [float(q[:, a:b].mean()) for a, b in phases],
        "runs": int(p.shape[0]),
    }


def _figures(out: Path, results: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from qmarl.runlog import RunDir

    def save(fig, name):
        tmp = out / f".{name}.tmp.png"
        fig.savefig(tmp, dpi=90)
        plt.close(fig)
        tmp.replace(out / name)

    if "fig4" in results["experiments"]:
        for key in ["total_reward", *METRIC_LABELS]:
            fig, ax = plt.subplots(figsize=(6, 3.6))
            for scheme in SCHEME_ORDER:
                curves = []
                for seed in range(results["seeds"]):
                    run = RunDir(out / "runs" / f"{scheme}_s{seed}")
                    if run.metrics.exists():
                        curves.append([float(r[key]) for r in run.read_metrics()])
                if not curves:
                    continue
                n = min(len(c) for c in curves)
                arr = np.asarray([c[:n] for c in curves])
                x = np.arange(1, n + 1)
                ax.plot(x, arr.mean(0), label=scheme)
                ax.fill_between(x, arr.min(0), arr.max(0), alpha=0.2)
            ax.set_title(METRIC_LABELS.get(key, "(total) reward"), fontsize=9)
            ax.set_xlabel("episode")
            ax.legend(fontsize=7)
            fig.tight_layout()
            save(fig, f"fig4_{key}.png")
    if "fig5" in results:
        f5 = results["fig5"]
        fig, ax = plt.subplots(figsize=(7, 3.6))
        ax.plot(np.arange(1, 61), f5["precision_per_round"], label="delivered precision [%]")
        for b in (15, 30, 45):
            ax.axvline(b + 0.5, color="grey", lw=0.8, ls="--")
        ax2 = ax.twinx()
        ax2.bar(
            np.arange(1, 61),
            f5["qc_rate_per_round"],
            alpha=0.25,
            color="purple",
            label="QC request rate",
        )
        ax.set_xlabel("round (minute)")
        ax.set_ylabel("precision [%]")
        ax2.set_ylabel("QC request rate")
        ax.set_title(
            "Fig. 5: robustness of quality control (phases: random, 61.9 %, 95.8 %, 97.1 %)",
            fontsize=9,
        )
        fig.tight_layout()
        save(fig, "fig5_robustness.png")
    if "fig6" in results:
        fig, ax = plt.subplots(figsize=(6, 3.6))
        for enc, cs in results["fig6"]["curves"].items():
            arr = np.asarray(cs)
            x = np.arange(1, arr.shape[1] + 1)
            label = {"angle": "1-variable", "dense2": "2-variable", "dense4": "4-variable"}[enc]
            ax.plot(x, arr.mean(0), label=label)
            ax.fill_between(x, arr.min(0), arr.max(0), alpha=0.2)
        ax.set_yscale("log")
        ax.set_xlabel("training step")
        ax.set_ylabel("MSE")
        ax.set_title(
            "Fig. 6: state-encoding mini-experiment (50 trainable rotations each)", fontsize=9
        )
        ax.legend(fontsize=8)
        fig.tight_layout()
        save(fig, "fig6_encoding.png")


def _report(results: dict) -> str:
    lines = ["# Reproduction report", ""]
    lines += [
        f"Command: `{results['command']}`",
        "",
        f"Profile `{results['profile']}`: {results['seeds']} seed(s), {results['episodes']} training episode(s) per run, "
        f"{results['eval_episodes']} greedy evaluation episode(s), backend `{results['backend']}`, "
        f"wall time {results['wall_time_s'] / 60:.1f} min.",
        "",
        "Versions: " + ", ".join(f"{k} {v}" for k, v in results["versions"].items()),
        "",
    ]
    if "table4" in results:
        lines += ["## Table IV (ours: mean +- 95 % CI across seeds; paper: their environment)", ""]
        schemes = [s for s in SCHEME_ORDER if s in results["table4"]]
        lines.append(
            "| metric | "
            + " | ".join(f"{s} (ours)" for s in schemes)
            + " | "
            + " | ".join(f"{s} (paper)" for s in schemes)
            + " |"
        )
        lines.append("|---" * (1 + 2 * len(schemes)) + "|")
        for key in ["total_reward", *METRIC_LABELS]:
            ours = []
            for s in schemes:
                m = results["table4"][s][key]
                ci = "" if math.isnan(m["ci95"]) else f" +- {m['ci95']:.1f}"
                ours.append(f"{m['mean']:.1f}{ci}")
            paper = [
                ("-" if key == "total_reward" else f"{PAPER_TABLE4[key][SCHEME_ORDER.index(s)]:g}")
                for s in schemes
            ]
            lines.append(
                f"| {METRIC_LABELS.get(key, 'total reward')} | "
                + " | ".join(ours)
                + " | "
                + " | ".join(paper)
                + " |"
            )
        lines.append("")
    if "fig4" in results["experiments"]:
        lines += ["## Fig. 4: training curves (mean, band min..max across seeds)", ""]
        lines += [f"![{k}](fig4_{k}.png)" for k in ["total_reward", *METRIC_LABELS]] + [""]
    if "fig5" in results:
        f5 = results["fig5"]
        lines += [
            "## Fig. 5: robustness of quality control",
            "",
            "![fig5](fig5_robustness.png)",
            "",
            "| phase | input precision | delivered precision [%] | QC request rate |",
            "|---|---|---|---|",
        ]
        for i, name in enumerate(["random {61.9, 95.8, 97.1} %", "61.9 %", "95.8 %", "97.1 %"]):
            lines.append(
                f"| {i + 1} | {name} | {f5['phase_precision'][i]:.1f} | {f5['phase_qc_rate'][i]:.2f} |"
            )
        lines += ["", f"({f5['runs']} runs of 60 rounds.)", ""]
    if "fig6" in results:
        lines += [
            "## Fig. 6: state encoding",
            "",
            "![fig6](fig6_encoding.png)",
            "",
            "| encoding | final MSE (mean +- std) |",
            "|---|---|",
        ]
        for enc, v in results["fig6"]["final"].items():
            lines.append(f"| {enc} | {v['final_mse_mean']:.4f} +- {v['final_mse_std']:.4f} |")
        lines.append("")
    return "\n".join(lines) + "\n"


def _versions() -> dict:
    import torch

    return {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
    }
