"""Reproduce the paper's evidence on our physics factory: Table IV, Fig. 4, Fig. 5, Fig. 6.

Every (scheme, seed) training is its own run directory under ``OUT/runs`` (config, metrics,
checkpoint, evaluation); a task skips what is finished and resumes what is not, so re-running
the same command on the same ``--out`` loses nothing and recomputes nothing. Tasks run on a
local process pool or as Ray tasks; results depend only on the seeds. The environment comes
from ``env_fn(cfg, **overrides)``, supplied by the CLI (the learner never imports the factory).

Modules: :mod:`~qmarl.reproduce.profile` (what runs, with which budgets),
:mod:`~qmarl.reproduce.orchestrate` (the experiments), :mod:`~qmarl.reproduce.tasks` (what a
worker runs), :mod:`~qmarl.reproduce.backends` (local or Ray), :mod:`~qmarl.reproduce.report`
(Table IV beside the paper's numbers, the figures, report.md).
"""

from qmarl.reproduce.orchestrate import reproduce
from qmarl.reproduce.profile import EXPERIMENTS, FIG5_PHASE_ROUNDS, PROFILES, SCHEME_ORDER, Profile
from qmarl.reproduce.report import PAPER_TABLE4, confidence_interval

__all__ = [
    "EXPERIMENTS",
    "FIG5_PHASE_ROUNDS",
    "PAPER_TABLE4",
    "PROFILES",
    "SCHEME_ORDER",
    "Profile",
    "confidence_interval",
    "reproduce",
]
