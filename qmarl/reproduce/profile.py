"""What one reproduction runs: the experiments, their budgets and where they run."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

from qmarl.errors import QmarlError

SCHEME_ORDER = ("proposed", "comp1", "comp2", "comp3", "comp4")
EXPERIMENTS = ("table4", "fig4", "fig5", "fig6")
BACKENDS = ("local", "ray")
FIG5_PHASE_ROUNDS = 15
"""rounds per input-precision phase of Fig. 5 (four phases); the CLI builds the factory's
precision schedule from this same number"""


@dataclass(frozen=True)
class Profile:
    """Budgets and placement of one reproduction (``Profile.named`` gives the presets)."""

    name: str
    """the preset it started from ('quick' or 'paper'), recorded in the report"""
    seeds: int
    """training seeds per scheme"""
    episodes: int
    """training episodes per run"""
    eval_episodes: int
    """greedy evaluation episodes per run"""
    fig5_runs: int
    """runs of the robustness experiment (Fig. 5)"""
    fig6_steps: int
    """training steps of the state-encoding mini-experiment (Fig. 6)"""
    fig6_seeds: int
    """seeds per encoding of Fig. 6"""
    rounds: int = 0
    """rounds per training episode (0: the scenario's)"""
    experiments: tuple[str, ...] = EXPERIMENTS
    """which of table4, fig4, fig5, fig6 to run"""
    backend: str = "local"
    """'local' (a process pool) or 'ray'"""
    workers: int = 2
    """parallel tasks"""
    ray_address: str | None = None
    """an existing Ray cluster to join (None: a local Ray instance)"""

    @classmethod
    def named(cls, name: str, **overrides) -> Profile:
        """The preset ``name`` with every override that is not None applied, validated."""
        if name not in PROFILES:
            raise QmarlError(f"unknown profile {name!r}; choose {' or '.join(PROFILES)}")
        known = {f.name for f in fields(cls)}
        bad = sorted(set(overrides) - known)
        if bad:
            raise QmarlError(f"unknown profile field {bad[0]!r}")
        return replace(PROFILES[name], **{k: v for k, v in overrides.items() if v is not None})

    def __post_init__(self):
        unknown = [e for e in self.experiments if e not in EXPERIMENTS]
        if unknown:
            raise QmarlError(
                f"unknown experiment {unknown[0]!r}; choose from {', '.join(EXPERIMENTS)}"
            )
        if self.backend not in BACKENDS:
            raise QmarlError(f"unknown backend {self.backend!r}; choose local or ray")
        for key in ("seeds", "episodes", "eval_episodes", "fig5_runs", "workers"):
            if getattr(self, key) < 1:
                raise QmarlError(f"profile {key} must be >= 1, got {getattr(self, key)}")

    @property
    def needs_runs(self) -> bool:
        """Whether any experiment needs trained (scheme, seed) runs."""
        return bool({"table4", "fig4", "fig5"} & set(self.experiments))

    @property
    def schemes(self) -> tuple[str, ...]:
        """The schemes to train: all five for Table IV / Fig. 4, else only the proposed one."""
        return SCHEME_ORDER if {"table4", "fig4"} & set(self.experiments) else ("proposed",)


PROFILES = {
    "quick": Profile(
        "quick", seeds=2, episodes=3, eval_episodes=2, fig5_runs=2, fig6_steps=150, fig6_seeds=3
    ),
    "paper": Profile(
        "paper",
        seeds=3,
        episodes=1000,
        eval_episodes=100,
        fig5_runs=100,
        fig6_steps=300,
        fig6_seeds=5,
    ),
}
