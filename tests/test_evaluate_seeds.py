"""``qmarl evaluate RUN RUN ...``: one scheme trained on several seeds, each run on the same
held-out episodes, and their mean with a 95 % Student-t confidence interval."""

import json
import math

import pytest

from qmarl.cli import main
from qmarl.reproduce import confidence_interval


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("seeds")
    out = {}
    for scheme, seed in (("proposed", 1), ("proposed", 2), ("proposed", 3), ("comp2", 1)):
        run = root / f"{scheme}-s{seed}"
        argv = ["train", "--scheme", scheme, "--drive", "abstract", "--updates", "1"]
        argv += ["--teacher", "none", "--seed", str(seed), "--out", str(run), "--quiet"]
        assert main(argv) == 0
        out[scheme, seed] = str(run)
    return out


def _json(capsys, *argv) -> dict:
    assert main(["evaluate", *argv, "--episodes", "2", "--seed", "9", "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_several_runs_are_each_evaluated_and_summarised_with_an_interval(runs, capsys):
    dirs = [runs["proposed", s] for s in (1, 2, 3)]
    alone = [_json(capsys, d) for d in dirs]
    both = _json(capsys, *dirs)
    assert [r["run"] for r in both["runs"]] == dirs
    for mode in ("greedy", "sampled"):
        means = [a["by_mode"][mode]["total_reward"]["mean"] for a in alone]
        assert both["summary"][mode]["runs"] == means  # each as if evaluated alone
        mean, half = confidence_interval(means)
        assert both["summary"][mode]["mean"] == pytest.approx(mean)
        assert both["summary"][mode]["ci95"] == pytest.approx(half) and half > 0
    assert len(set(both["summary"]["greedy"]["runs"])) > 1  # different seeds, different play
    assert main(["evaluate", *dirs, "--episodes", "2", "--mode", "greedy"]) == 0
    text = capsys.readouterr().out
    assert "3 runs" in text and "mean, 95 % CI over the runs" in text


def test_one_run_keeps_its_own_output_and_a_summary_has_no_interval(runs, capsys):
    one = _json(capsys, runs["proposed", 1])
    assert "summary" not in one and one["scheme"] == "proposed"
    mean, half = confidence_interval([1.0])
    assert mean == 1.0 and math.isnan(half)


def test_runs_of_different_schemes_or_remote_play_are_refused_in_one_line(runs, capsys):
    argv = ["evaluate", runs["proposed", 1], runs["comp2", 1], "--episodes", "1"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "one scheme on one floor plan" in err
    argv = ["evaluate", runs["proposed", 1], runs["proposed", 2], "--vda5050"]
    assert main(argv) == 2
    assert "in process only" in capsys.readouterr().err
