"""What a newcomer's first commands get: the tuned config, one thread per process, and the
training budget named for what it counts (updates; episodes = updates x envs)."""

import os
import subprocess
import sys

import pytest

from qmarl.cli import build_parser
from qmarl.cli.train import resolve_config
from qmarl.config import CONFIG_DIR, load_config
from qmarl.errors import ConfigError
from qmarl.runtime import DEFAULT_THREADS, THREADS_ENV, resolve_threads


def _train_args(tmp_path, *argv):
    return build_parser().parse_args(["train", "--out", str(tmp_path / "run"), *argv])


def test_train_without_config_gets_the_tuned_settings_of_the_scheme(tmp_path):
    for scheme in ("proposed", "comp2"):
        cfg = resolve_config(_train_args(tmp_path, "--scheme", scheme))
        tuned = load_config(CONFIG_DIR / f"{scheme}.toml")
        assert cfg == tuned and cfg.scheme == scheme
        # the learning options docs/learning.md measured, not the paper's literal loop
        assert (cfg.advantage, cfg.credit, cfg.envs, cfg.epochs) == ("gae", "factors", 2, 8)
        assert cfg.model[scheme]["readout"] == "factored"
        # round 2 of the tuning protocol: the planner as a teacher, 5 % of the budget
        assert (cfg.teacher, cfg.demonstration_episodes) == ("planner", 50)
        # round 4: the tuned rule as the prior and as the teacher's base policy
        assert cfg.model[scheme]["prior"] == "rule_tuned"
        assert cfg.model["planner"]["base"] == "rule_tuned"
    assert load_config(CONFIG_DIR / "planner.toml").model["planner"].get("base", "rule") == "rule"
    # round 15: every learner trains the protocol's 1,000 episodes; the yardsticks play 300
    for scheme, episodes in (
        ("proposed", 1000),
        ("comp1", 1000),
        ("comp2", 1000),
        ("comp3", 1000),
        ("comp4", 300),
        ("rule", 300),
        ("planner", 300),
    ):
        cfg = resolve_config(_train_args(tmp_path, "--scheme", scheme))
        assert (cfg.scheme, cfg.episodes) == (scheme, episodes)
    paper = resolve_config(
        _train_args(tmp_path, "--scheme", "proposed", "--config", str(CONFIG_DIR / "paper.toml"))
    )
    assert (paper.advantage, paper.credit, paper.envs, paper.epochs) == ("td", "shared", 1, 1)
    assert paper.updates == 1000 and paper.episodes == 1000


def test_train_help_says_which_config_is_which(capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["train", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "configs/<scheme>.toml" in text and "--config configs/paper.toml" in text
    assert "training episodes = updates x envs" in text


def test_the_budget_counts_updates_and_says_how_many_episodes(tmp_path):
    cfg = resolve_config(_train_args(tmp_path, "--scheme", "comp4", "--updates", "7"))
    assert (cfg.updates, cfg.envs, cfg.episodes) == (7, 2, 14)
    with pytest.raises(ConfigError, match="--episodes was renamed --updates"):
        resolve_config(_train_args(tmp_path, "--scheme", "comp4", "--episodes", "7"))
    old = tmp_path / "old.toml"
    old.write_text("[train]\nepisodes = 300\n")
    with pytest.raises(ConfigError, match="key 'episodes' was renamed 'updates'"):
        load_config(old)


def test_metrics_count_updates_and_training_episodes(tmp_path):
    from qmarl.cli import main

    out = tmp_path / "run"
    argv = ["train", "--scheme", "comp4", "--updates", "3", "--episode-rounds", "2"]
    assert main([*argv, "--out", str(out), "--quiet", "--physics-cache", "off"]) == 0
    lines = (out / "metrics.csv").read_text().splitlines()
    header = lines[0].split(",")
    assert header[:2] == ["update", "episodes"] and "episode" not in header
    rows = [dict(zip(header, line.split(","), strict=True)) for line in lines[1:]]
    assert [(r["update"], r["episodes"]) for r in rows] == [("1", "2"), ("2", "4"), ("3", "6")]


def test_one_thread_per_process_unless_the_user_says_otherwise(monkeypatch):
    monkeypatch.delenv(THREADS_ENV, raising=False)
    assert resolve_threads() == DEFAULT_THREADS == 1
    assert resolve_threads(3) == 3
    monkeypatch.setenv(THREADS_ENV, "2")
    assert resolve_threads() == 2
    monkeypatch.setenv(THREADS_ENV, "many")
    with pytest.raises(ConfigError, match=r"\$QMARL_THREADS: must be an integer"):
        resolve_threads()
    with pytest.raises(ConfigError, match="threads must be >= 0"):
        resolve_threads(-1)


@pytest.mark.parametrize("flag,want", [([], 1), (["--threads", "2"], 2)])
def test_a_qmarl_command_runs_torch_with_the_chosen_threads(tmp_path, flag, want):
    # the command runs in a fresh process on this machine's cores (2 here): torch's own
    # default would be one thread per core
    probe = (
        "import sys, torch; from qmarl.cli import main;"
        f"code = main({[*flag, 'circuit', '--kind', 'actor']!r});"
        "print(torch.get_num_threads()); sys.exit(code)"
    )
    env = {k: v for k, v in os.environ.items() if k not in (THREADS_ENV, "OMP_NUM_THREADS")}
    r = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, env=env, timeout=300
    )
    assert r.returncode == 0, r.stderr
    assert int(r.stdout.split()[-1]) == want


def test_results_do_not_depend_on_the_thread_count_or_the_cpus_kernels(tmp_path):
    # torch's AVX-512 and AVX2 kernels, and MKL's default GEMM path at 1 and 2 threads, wrote
    # different metrics.csv bytes for the same seed; a qmarl process runs the portable ones
    def train(name, *flags, **env):
        out = tmp_path / name
        argv = [*flags, "train", "--scheme", "proposed", "--updates", "2", "--episode-rounds"]
        argv += ["3", "--teacher", "none", "--out", str(out), "--quiet", "--physics-cache", "off"]
        probe = (
            "import sys, torch; from qmarl.cli import main; code = main(sys.argv[1:]);"
            "print(torch.backends.cpu.get_cpu_capability()); sys.exit(code)"
        )
        r = subprocess.run(
            [sys.executable, "-c", probe, *argv],
            capture_output=True,
            text=True,
            env=os.environ | env,
            timeout=600,
        )
        assert r.returncode == 0, r.stderr
        return (out / "metrics.csv").read_bytes(), r.stdout.split()[-1]

    one, capability = train("one")
    two, _ = train("two", "--threads", "2")
    assert one == two
    if capability != "AVX2":  # a CPU without AVX2 keeps its own kernels
        pytest.skip(f"no AVX2 here ({capability})")
    native, native_capability = train("native", QMARL_KERNELS="native")
    if native_capability != "AVX2":  # an AVX-512 machine: its own kernels round otherwise
        assert native != one
