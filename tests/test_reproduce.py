"""qmarl reproduce: a complete report from tiny budgets, resumable, same numbers on Ray."""

import json
import math
import subprocess
import sys

import pytest
import torch

from qmarl.encoding_experiment import target_function
from qmarl.reproduce import confidence_interval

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
