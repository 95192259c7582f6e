"""The reproduction: which tasks to run for the requested experiments, caching, the outputs."""

from __future__ import annotations

import json
import platform
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from qmarl.config import TrainConfig
from qmarl.io import atomic_write_text
from qmarl.reproduce import report as R
from qmarl.reproduce.backends import make_backend
from qmarl.reproduce.encoding import summary
from qmarl.reproduce.profile import FIG5_PHASE_ROUNDS, Profile
from qmarl.reproduce.tasks import encoding_run, robustness_run, train_and_evaluate

FIG5_ROUNDS = len(R.FIG5_PHASES) * FIG5_PHASE_ROUNDS


def reproduce(
    out: str | Path,
    profile: Profile,
    env_fn: Callable,
    fig5_options: dict,
    base: TrainConfig | dict[str, TrainConfig] | None = None,
    command: str = "",
    versions: dict | None = None,
    log: Callable = print,
    setting: dict | None = None,
) -> dict:
    """Run ``profile``'s experiments into ``out``; returns the results dictionary.

    ``env_fn(cfg, **overrides)`` builds the environment (the CLI supplies it), ``fig5_options``
    are the reset options of the robustness experiment (its precision schedule, in phases of
    ``FIG5_PHASE_ROUNDS`` rounds), ``base`` the training config every run starts from, or one
    per scheme (``{scheme: TrainConfig}``: the tuned configs differ by scheme).
    """
    out = Path(out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    start = time.time()
    runner = make_backend(profile.backend, profile.workers, profile.ray_address)
    results: dict = {
        "profile": profile.name,
        "seeds": profile.seeds,
        "episodes": profile.episodes,
        "eval_episodes": profile.eval_episodes,
        "rounds": profile.rounds,
        "backend": profile.backend,
        "experiments": list(profile.experiments),
        "setting": setting or {},
    }
    try:
        if profile.needs_runs:
            evals = _train_runs(out, profile, runner, env_fn, base or TrainConfig(), log)
            results["runs"] = [
                {"scheme": e["scheme"], "seed": e["seed"], "summary": e["summary"]} for e in evals
            ]
            results["table4"] = R.table4(evals)
            if "fig4" in profile.experiments:
                results["fig4_final"] = R.fig4_final(out, profile.seeds)
        if "fig5" in profile.experiments:
            results["fig5"] = _fig5(out, profile, runner, env_fn, fig5_options, log)
        if "fig6" in profile.experiments:
            results["fig6"] = _fig6(out, profile, runner, log)
    finally:
        runner.close()
    results["wall_time_s"] = time.time() - start
    results["versions"] = _versions() | (versions or {})
    results["command"] = command
    R.figures(out, results, FIG5_PHASE_ROUNDS)
    atomic_write_text(
        out / "results.json",
        json.dumps(_without_wall(results) | {"wall_time_s": results["wall_time_s"]}, indent=1),
    )
    atomic_write_text(out / "report.md", R.report(results, FIG5_PHASE_ROUNDS))
    return results


def run_config(
    base: TrainConfig | dict[str, TrainConfig], profile: Profile, scheme: str, seed: int
) -> TrainConfig:
    """The validated training config of the (scheme, seed) run: the profile's training
    episodes as whole updates of ``base.envs`` episodes each (rounded up)."""
    base = base[scheme] if isinstance(base, dict) else base
    rounds = {"episode_rounds": profile.rounds} if profile.rounds else {}
    updates = -(-profile.episodes // base.envs)
    changes = {"scheme": scheme, "seed": seed, "updates": updates}
    return TrainConfig(**(vars(base) | changes | {"env": base.env | rounds})).validate()


def _train_runs(out: Path, profile: Profile, runner, env_fn, base, log) -> list:
    calls = [
        (
            vars(run_config(base, profile, scheme, seed)),
            str(out / "runs" / f"{scheme}_s{seed}"),
            profile.eval_episodes,
            env_fn,
        )
        for scheme in profile.schemes
        for seed in range(profile.seeds)
    ]
    log(
        f"training and evaluating {len(calls)} runs on the {profile.backend} backend "
        f"({profile.workers} workers)"
    )
    return runner.map(train_and_evaluate, calls)


def _fig5(out: Path, profile: Profile, runner, env_fn, options: dict, log) -> dict:
    key = {
        "runs": profile.fig5_runs,
        "seeds": profile.seeds,
        "episodes": profile.episodes,
        "rounds": profile.rounds,
    }
    fig5 = _cached(out / "fig5.json", key)
    if fig5 is None:
        log("robustness experiment (Fig. 5)")
        call = (str(out / "runs" / "proposed_s0"), profile.fig5_runs, FIG5_ROUNDS, env_fn, options)
        fig5 = R.fig5_summary(runner.map(robustness_run, [call])[0], FIG5_PHASE_ROUNDS)
        _store(out / "fig5.json", key, fig5)
    return fig5


def _fig6(out: Path, profile: Profile, runner, log) -> dict:
    key = {"steps": profile.fig6_steps, "seeds": profile.fig6_seeds}
    fig6 = _cached(out / "fig6.json", key)
    if fig6 is None:
        log("state-encoding mini-experiment (Fig. 6)")
        calls = [
            (e, s, profile.fig6_steps)
            for e in ("angle", "dense2", "dense4")
            for s in range(profile.fig6_seeds)
        ]
        curves = runner.map(encoding_run, calls)
        by_enc: dict[str, list] = {}
        for (e, _, _), c in zip(calls, curves, strict=True):
            by_enc.setdefault(e, []).append(c)
        fig6 = {"curves": by_enc, "final": summary(by_enc)}
        _store(out / "fig6.json", key, fig6)
    return fig6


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


def _versions() -> dict:
    import torch

    return {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
    }
