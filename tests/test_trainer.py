"""The CTDE trainer: it learns, it is deterministic, resumable, and its CLI refuses bad input."""

import functools
import shutil
import subprocess
import sys

import pytest
import torch
from cli_helpers import tiny_train

from qmarl.config import TrainConfig
from qmarl.errors import QmarlError
from qmarl.learn.trainer import Trainer, build_models, td_errors
from qmarl.models.nets import count_parameters
from qmarl.models.schemes import SCHEMES
from qmarl.run.evaluate import evaluate_policy
from qmarl.run.toy_env import TargetGame

PAPER_COUNTS = {
    "proposed": 110,
    "comp1": 110,
    "comp2": 110,
    "comp3": 40_000,
    "comp4": 0,
    "rule": 0,
    "planner": 0,
}


def factory_fn(**kw):
    import factory3d

    return functools.partial(factory3d.make_env, "lcd_factory", **({"episode_rounds": 2} | kw))


@pytest.mark.parametrize("scheme", sorted(SCHEMES))
def test_parameter_counts_match_table_iii(scheme):
    actor, critic, _ = build_models(TrainConfig(scheme=scheme), [6, 8, 16, 8])
    n = count_parameters(actor) + count_parameters(critic)
    assert abs(n - PAPER_COUNTS[scheme]) <= 0.1 * PAPER_COUNTS[scheme]


@pytest.mark.slow
@pytest.mark.parametrize("scheme,episodes", [("proposed", 400), ("comp3", 100)])
def test_learner_reaches_90_percent_of_the_optimum_on_a_known_game(scheme, episodes):
    # The paper's raw TD advantage with beta_c = 35 starts from a critic bias of up to +-35,
    # which drowns this game's 0..2 rewards for many episodes; standardised advantages remove
    # that bias, so a few hundred episodes suffice to check that credit assignment works.
    env_fn = functools.partial(TargetGame, n_agents=2, horizon=4)
    for seed in range(3):
        cfg = TrainConfig(
            scheme=scheme,
            updates=episodes,
            seed=seed,
            envs=8,
            target_update=1,
            gamma=0.9,
            normalize_advantage=True,
        )
        trainer = Trainer(cfg, env_fn, log=lambda *a: None, progress=False)
        trainer.train()
        greedy = evaluate_policy(trainer.actor, env_fn, episodes=1, seed=seed)[0]["total_reward"]
        assert greedy >= 0.9 * TargetGame(2, horizon=4).optimal_return, (scheme, seed, greedy)


@pytest.mark.parametrize("scheme", sorted(SCHEMES))
def test_each_scheme_trains_two_episodes_on_the_factory(tmp_path, scheme):
    cfg = TrainConfig(scheme=scheme, updates=2, seed=1)
    # the planner looks ahead hundreds of rounds per round: on the abstract factory here
    env_fn = factory_fn(drive="abstract") if scheme == "planner" else factory_fn()
    rows = Trainer(cfg, env_fn, out=tmp_path / scheme, log=lambda *a: None, progress=False).train()
    assert len(rows) == 2 and all(r["total_reward"] <= 0 for r in rows)
    for f in ("config.toml", "metrics.csv", "checkpoint.pt", "curves.png"):
        assert (tmp_path / scheme / f).stat().st_size > 0


LEARNING_OPTIONS = {
    "gae": {"advantage": "gae"},
    "shares": {"advantage": "gae", "credit": "shares"},
    "ppo": {"advantage": "gae", "epochs": 3, "clip_ratio": 0.2},
    "entropy": {"entropy_coef": 0.05},
    "scale+clip+decay": {"reward_scale": 0.1, "max_grad_norm": 0.5, "lr_decay": True},
    "normalised": {"normalize_advantage": True, "envs": 2},
}


@pytest.mark.parametrize("scheme", ["proposed", "comp2"])
@pytest.mark.parametrize("option", sorted(LEARNING_OPTIONS))
def test_each_learning_option_trains_and_changes_the_update(scheme, option):
    """Every option runs end to end on the factory and changes what the update does."""
    weights = {}
    for name, extra in (("paper", {}), (option, LEARNING_OPTIONS[option])):
        cfg = TrainConfig(scheme=scheme, updates=2, seed=5, target_update=1, **extra)
        trainer = Trainer(cfg, factory_fn(), log=lambda *a: None, progress=False)
        rows = trainer.train()
        assert len(rows) == 2 and all(torch.isfinite(torch.tensor(r["entropy"])) for r in rows)
        weights[name] = torch.cat([p.detach().flatten() for p in trainer.actor.parameters()])
    assert not torch.allclose(weights["paper"], weights[option]), option


def test_factored_readout_gives_a_product_policy():
    cfg = TrainConfig(scheme="proposed", model={"proposed": {"readout": "factored"}})
    actor, _, _ = build_models(cfg, [6, 8, 16, 8])
    logits = actor(torch.rand(5, 8, generator=torch.Generator().manual_seed(0)))
    p = torch.softmax(logits, -1).reshape(5, 2, 2, 2)  # (i, p, q) of a = (i * 2 + p) * 2 + q
    marg = [p.sum(dim=(2, 3)), p.sum(dim=(1, 3)), p.sum(dim=(1, 2))]
    product = marg[0][:, :, None, None] * marg[1][:, None, :, None] * marg[2][:, None, None, :]
    assert torch.allclose(p, product, atol=1e-6)
    assert count_parameters(actor) == 54


def test_rule_follows_its_definition():
    import numpy as np

    actor, critic, _ = build_models(TrainConfig(scheme="rule"), [6, 8, 16, 8])
    assert critic is None and count_parameters(actor) == 0
    # (bits b2 b1 b0, own load, W1, W2, precision, t/T)
    obs = np.array(
        [
            [0, 0, 0, 0.5, 0.5, 0.5, 0.9, 0.0],  # amr_0, full enough: large quantity
            [1, 0, 1, 0.5, 0.5, 0.5, 0.9, 0.0],  # amr_5: the other half of the fleet
            [0, 0, 0, 0.2, 0.5, 0.5, 0.6, 0.0],  # carries 100 kg < 180: small quantity
            [1, 0, 1, 0.5, 0.9, 0.1, 0.9, 0.0],  # W2 nearly empty: everyone goes there
            [0, 0, 0, 0.5, 0.9, 0.1, 0.9, 0.0],
        ],
        dtype=np.float32,
    )
    i, p, q = actor.layout.split(actor.choose(obs))
    assert i.tolist() == [0, 1, 0, 1, 1]
    assert p.tolist() == [1, 1, 0, 1, 1]
    assert q.tolist() == [0] * 5


@pytest.mark.parametrize("scheme", ["proposed", "comp1"])
def test_parameter_shift_and_autograd_give_the_same_first_update(scheme):
    grads = {}
    g = torch.Generator().manual_seed(0)
    t, k, n, o, s = 3, 2, 6, 8, 16
    batch = {
        "obs": torch.rand(t, k, n, o, generator=g),
        "states": torch.rand(t, k, s, generator=g),
        "next_obs": torch.rand(t, k, n, o, generator=g),
        "next_states": torch.rand(t, k, s, generator=g),
        "rewards": -torch.rand(t, k, generator=g),
        "dones": torch.zeros(t, k),
        "actions": torch.randint(0, 8, (t, k, n), generator=g),
    }
    batch = {key: v.double() if v.is_floating_point() else v for key, v in batch.items()}
    for mode in ("backprop", "parameter_shift"):
        cfg = TrainConfig(scheme=scheme, grad=mode)
        actor, critic, target = (m.double() for m in build_models(cfg, [n, o, s, 8]))
        y = td_errors(
            critic,
            target,
            batch["states"],
            batch["obs"],
            batch["rewards"],
            batch["next_states"],
            batch["next_obs"],
            batch["dones"],
            0.99,
        )
        logp = (
            torch.log_softmax(actor(batch["obs"].reshape(-1, o)), -1)
            .gather(1, batch["actions"].reshape(-1, 1))
            .reshape(t, k, n)
        )
        ((y**2).sum(0).mean() - (y.detach()[..., None] * logp).sum((0, 2)).mean()).backward()
        grads[mode] = torch.cat([p.grad.flatten() for m in (actor, critic) for p in m.parameters()])
    assert torch.allclose(grads["backprop"], grads["parameter_shift"], atol=1e-5, rtol=0)


def test_same_seed_same_metrics_and_independent_of_workers(tmp_path):
    def run(name, workers):
        cfg = TrainConfig(scheme="proposed", updates=2, envs=2, workers=workers, seed=4)
        Trainer(cfg, factory_fn(), out=tmp_path / name, log=lambda *a: None, progress=False).train()
        return (tmp_path / name / "metrics.csv").read_text()

    a = run("a", 0)
    assert a == run("b", 0)
    assert a == run("c", 2)


@pytest.mark.parametrize("cache", ["off", "on"])
def test_resumed_run_equals_uninterrupted_run(tmp_path, cache):
    # with the cache on, the full run meets it cold (every round simulated and stored), the
    # interrupted and resumed run warm (every round looked up): the files must not differ
    kw = {} if cache == "off" else {"physics_cache": str(tmp_path / "rounds.sqlite")}
    full = TrainConfig(scheme="comp2", updates=4, seed=2, checkpoint_every=2)
    quiet = {"log": lambda *a: None, "progress": False}
    Trainer(full, factory_fn(**kw), out=tmp_path / "full", **quiet).train()
    part = TrainConfig(scheme="comp2", updates=2, seed=2, checkpoint_every=2)
    Trainer(part, factory_fn(**kw), out=tmp_path / "part", **quiet).train()
    part.updates = 4
    Trainer(part, factory_fn(**kw), out=tmp_path / "part", **quiet).train(resume=True)
    assert (tmp_path / "full" / "metrics.csv").read_bytes() == (
        tmp_path / "part" / "metrics.csv"
    ).read_bytes()
    if cache == "on":  # the resumed run did look its rounds up
        env = factory_fn(**kw)()
        assert 0 < len(env.physics.cache) <= 4 * 2  # 4 updates x 1 env x 2 rounds
        env.close()


def _cli(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "qmarl", *args], capture_output=True, text=True, cwd=cwd, timeout=300
    )


def test_cli_trains_and_evaluates(tmp_path):
    out = tmp_path / "run"
    r = _cli(*tiny_train("comp4", out))
    assert r.returncode == 0, r.stderr
    assert "0 trainable parameters" in r.stdout
    r = _cli("evaluate", str(out), "--episodes", "1", "--json")
    assert r.returncode == 0, r.stderr
    import json

    assert json.loads(r.stdout)["metrics"]["total_reward"]["mean"] < 0


def test_cli_refuses_bad_input_with_one_line_and_keeps_files(tmp_path):
    out = tmp_path / "run"
    assert _cli(*tiny_train("comp4", out)).returncode == 0
    before = _files(out)
    bad_toml = tmp_path / "bad.toml"
    bad_toml.write_text("[train]\ngamma = 1.5\n")
    unknown_key = tmp_path / "unknown.toml"
    unknown_key.write_text("episods = 3\n")
    corrupt = tmp_path / "corrupt"
    shutil.copytree(out, corrupt)
    (corrupt / "checkpoint.pt").write_bytes((corrupt / "checkpoint.pt").read_bytes()[:100])
    cases = [
        (("train", "--scheme", "comp9", "--out", str(tmp_path / "x")), "unknown scheme 'comp9'"),
        (
            ("train", "--config", str(bad_toml), "--out", str(tmp_path / "y")),
            "key 'gamma': must be in [0, 1]",
        ),
        (
            ("train", "--config", str(unknown_key), "--out", str(tmp_path / "y")),
            "unknown key 'episods'",
        ),
        (
            ("train", "--scenario", "atlantis", "--out", str(tmp_path / "z")),
            "unknown scenario 'atlantis'",
        ),
        (("train", "--scheme", "comp4", "--out", str(out)), "already holds a run"),
        (("evaluate", str(tmp_path / "missing")), "no such run directory"),
        (("evaluate", str(corrupt)), "unreadable checkpoint"),
        (
            ("train", "--updates", "0", "--out", str(tmp_path / "w")),
            "key 'updates': must be >= 1",
        ),
    ]
    for args, message in cases:
        r = _cli(*args)
        assert r.returncode == 2, (args, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and message in lines[0] and "Traceback" not in r.stderr, (
            args,
            r.stderr,
        )
    assert _files(out) == before


def _files(folder):
    """Every file below ``folder`` (relative path -> bytes)."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def test_a_non_finite_gradient_is_refused_naming_the_parameter():
    """The gradients are checked with one total norm per model; a non-finite one is named."""
    env_fn = functools.partial(TargetGame, n_agents=2, horizon=4)
    trainer = Trainer(
        TrainConfig(scheme="comp3", updates=2, seed=0), env_fn, log=lambda *a: None, progress=False
    )
    real_start = trainer._start

    def start(*args, **kwargs):
        out = real_start(*args, **kwargs)
        name, p = list(trainer.critic.named_parameters())[-1]
        p.register_hook(lambda g: g * float("nan"))
        start.name = name
        return out

    trainer._start = start
    with pytest.raises(QmarlError, match=r"update 1: non-finite gradient of critic\.") as info:
        trainer.train()
    assert start.name in str(info.value)
