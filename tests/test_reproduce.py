"""qmarl reproduce: a complete report from tiny budgets, resumable, same numbers on Ray."""

import json
import math
import subprocess
import sys

import pytest
import torch

from qmarl.reproduce import confidence_interval
from qmarl.reproduce.encoding import target_function

TINY = [
    "--seeds",
    "1",
    "--episodes",
    "1",
    "--eval-episodes",
    "1",
    "--rounds",
    "2",
    "--workers",
    "2",
]


def _reproduce(out, *extra):
    return subprocess.run(
        [sys.executable, "-m", "qmarl", "reproduce", "--out", str(out), *TINY, *extra],
        capture_output=True,
        text=True,
        timeout=900,
    )


def test_confidence_interval_by_hand():
    mean, half = confidence_interval([1.0, 2.0, 3.0])
    assert mean == 2.0 and math.isclose(half, 4.303 * 1.0 / math.sqrt(3), rel_tol=1e-6)
    mean, half = confidence_interval([5.0])
    assert mean == 5.0 and math.isnan(half)


def test_fig6_target_function_by_hand():
    bits = torch.tensor(
        [[1, 0, 0, 0], [0, 1, 0, 1], [1, 1, 1, 1], [0, 0, 0, 0]], dtype=torch.float64
    )
    assert target_function(bits).tolist() == [1.0, 0.625, 1.875, 0.0]


@pytest.mark.slow
def test_quick_reproduction_writes_a_complete_report_and_resumes(tmp_path):
    out = tmp_path / "rep"
    r = _reproduce(out)
    assert r.returncode == 0, r.stderr[-3000:]
    for name in [
        "report.md",
        "results.json",
        "fig5_robustness.png",
        "fig6_encoding.png",
        "fig4_total_reward.png",
        "fig4_precision.png",
    ]:
        assert (out / name).stat().st_size > 0, name
    results = json.loads((out / "results.json").read_text())
    assert set(results["table4"]) == {"proposed", "comp1", "comp2", "comp3", "comp4"}
    report = (out / "report.md").read_text()
    assert "Table IV" in report and "(paper)" in report and "fig5_robustness.png" in report
    stamps = {p: p.stat().st_mtime_ns for p in (out / "runs").rglob("*") if p.is_file()}
    again = _reproduce(out)
    assert again.returncode == 0, again.stderr[-3000:]
    assert {
        p: p.stat().st_mtime_ns for p in (out / "runs").rglob("*") if p.is_file()
    } == stamps  # nothing re-ran


def test_reproduction_runs_each_scheme_with_its_config_on_the_abstract_factory(tmp_path):
    # --config tuned: every scheme's own configs/<scheme>.toml; paper: configs/paper.toml
    for config, advantage in (("tuned", "gae"), ("paper", "td")):
        out = tmp_path / config
        r = _reproduce(out, "--drive", "abstract", "--config", config, "--experiments", "fig4")
        assert r.returncode == 0, r.stderr[-3000:]
        run_cfg = (out / "runs" / "comp3_s0" / "config.toml").read_text()
        assert f'advantage = "{advantage}"' in run_cfg and 'drive = "abstract"' in run_cfg
        results = json.loads((out / "results.json").read_text())
        assert results["setting"] == {
            "factory": "lcd_factory",
            "drive": "abstract",
            "config": config,
        }
        assert set(results["fig4_final"]) == {"proposed", "comp1", "comp2", "comp3", "comp4"}
        assert results["fig4_final"]["comp4"]["paper"] == [-200.0, -200.0]
        report = (out / "report.md").read_text()
        assert f"config `{config}`" in report and "| comp4 | " in report and "| -200 |" in report


@pytest.mark.slow
def test_ray_backend_gives_the_same_numbers_as_local(tmp_path):
    pytest.importorskip("ray")
    local, ray = tmp_path / "local", tmp_path / "ray"
    args = ("--experiments", "table4,fig6")
    assert _reproduce(local, *args).returncode == 0
    r = _reproduce(ray, *args, "--backend", "ray")
    assert r.returncode == 0, r.stderr[-3000:]
    a, b = (json.loads((d / "results.json").read_text()) for d in (local, ray))
    assert a["table4"] == b["table4"] and a["fig6"] == b["fig6"]


def test_profile_applies_overrides_and_names_bad_fields():
    from qmarl.errors import QmarlError
    from qmarl.reproduce import PROFILES, Profile

    p = Profile.named("paper", seeds=1, episodes=None, experiments=("fig6",))
    assert (p.name, p.seeds, p.episodes) == ("paper", 1, PROFILES["paper"].episodes)
    assert not p.needs_runs and Profile.named("quick", experiments=("fig5",)).schemes == (
        "proposed",
    )
    with pytest.raises(QmarlError, match="unknown experiment 'fig7'"):
        Profile.named("quick", experiments=("table4", "fig7"))
    with pytest.raises(QmarlError, match="unknown backend 'dask'"):
        Profile.named("quick", backend="dask")
    with pytest.raises(QmarlError, match="unknown profile 'huge'"):
        Profile.named("huge")
    with pytest.raises(QmarlError, match="seeds must be >= 1"):
        Profile.named("quick", seeds=0)


def test_paper_table4_is_keyed_by_scheme_and_metric():
    from qmarl.metrics import TABLE4_KEYS
    from qmarl.reproduce import PAPER_TABLE4, SCHEME_ORDER

    assert set(PAPER_TABLE4) == set(SCHEME_ORDER)
    assert all(tuple(row) == TABLE4_KEYS[:8] for row in PAPER_TABLE4.values())
    # spot checks against the paper's Table IV
    assert PAPER_TABLE4["proposed"]["warehouse_load"] == 511
    assert PAPER_TABLE4["comp3"]["warehouse_overflow"] == 5.1
    assert PAPER_TABLE4["comp4"]["precision"] == 89.3


def test_report_puts_each_scheme_beside_its_paper_numbers():
    from qmarl.metrics import TABLE4_KEYS
    from qmarl.reproduce.report import fig5_summary, report, table4

    evals = [
        {
            "scheme": s,
            "seed": seed,
            "summary": {k: {"mean": 10.0 * i + seed} for k in ("total_reward", *TABLE4_KEYS)},
        }
        for i, s in enumerate(("comp3", "proposed"))
        for seed in (0, 1)
    ]
    table = table4(evals)
    assert list(table) == ["proposed", "comp3"]  # the paper's order, not the input's
    assert (
        table["comp3"]["amr_load"]["mean"] == 0.5 and table["proposed"]["amr_load"]["mean"] == 10.5
    )
    fig5 = fig5_summary({"precision": [[1, 1, 2, 2, 3, 3, 4, 4]], "qc_rate": [[0] * 8]}, 2)
    assert fig5["phase_precision"] == [1.0, 2.0, 3.0, 4.0] and fig5["runs"] == 1
    results = {
        "command": "qmarl reproduce",
        "profile": "quick",
        "seeds": 2,
        "episodes": 1,
        "eval_episodes": 1,
        "backend": "local",
        "wall_time_s": 60.0,
        "versions": {},
        "experiments": ["table4", "fig5"],
        "table4": table,
        "fig5": fig5,
    }
    text = report(results, phase_rounds=2)
    row = next(
        line for line in text.splitlines() if line.startswith("| (b) avg. load of warehouse")
    )
    # ours: proposed 10.5 +- CI, comp3 0.5 +- CI; paper: proposed 511, comp3 244
    assert row.split(" | ")[1].startswith("10.5 +- ") and row.rstrip(" |").endswith("511 | 244")
    assert "(1 runs of 8 rounds.)" in text
