"""The planner as a teacher (qmarl.learn.teacher): its demonstrations, cloning, kickstarting."""

import functools
import os
import sys

import numpy as np
import pytest
import torch

from factory3d import make_env
from qmarl.config import TrainConfig
from qmarl.errors import ConfigError
from qmarl.learn import cloning, teacher
from qmarl.learn.cloning import cloning_loss, pretrain
from qmarl.learn.teacher import (
    TEACHER_SEED_OFFSET,
    cache_key,
    demonstrations,
    resolve_cache_dir,
    teacher_meta,
)
from qmarl.learn.trainer import Trainer, build_models
from qmarl.run.envpool import EnvPool
from qmarl.run.rollout import Policy, rollout

ENV = {"drive": "abstract", "episode_rounds": 5}
env_fn = functools.partial(make_env, "lcd_factory", **ENV)


def config(**kw) -> TrainConfig:
    values = {
        "scheme": "comp2",
        "env": dict(ENV),
        "teacher": "planner",
        "teacher_episodes": 2,
        "teacher_steps": 40,
        "teacher_batch": 0,
        "actor_lr": 0.05,
        "updates": 2,
    }
    return TrainConfig(**(values | kw)).validate()


def test_demonstrations_are_the_planners_own_choices_on_their_own_seeds(tmp_path):
    cfg = config()
    demos = demonstrations(cfg, env_fn, tmp_path / "d.npz", log=lambda *a: None)
    assert demos.obs.shape == (2 * 5 * 6, 8) and demos.actions.shape == (60,)
    # the same episodes played by the planner scheme itself, on the teacher's seeds
    with EnvPool(env_fn, 1, 0) as pool:
        planner, _, _ = build_models(TrainConfig(scheme="planner", env=dict(ENV)), pool.sizes)
        ep = rollout(pool, Policy(planner), [TEACHER_SEED_OFFSET], greedy=True)
    np.testing.assert_array_equal(demos.actions[:30], ep.stacked("actions").reshape(-1))
    np.testing.assert_array_equal(demos.obs[:30], ep.stacked("obs").reshape(-1, 8))
    assert demos.returns[0] == pytest.approx(ep.total_reward())
    # read back, not played again: the same arrays
    again = demonstrations(cfg, lambda: pytest.fail("played again"), tmp_path / "d.npz")
    np.testing.assert_array_equal(again.actions, demos.actions)


def test_the_teachers_margin_reaches_its_planner(tmp_path):
    """``[model.planner] margin``: with a margin above every gain in Q the teacher labels every
    state with its base rule's choice; at margin 0 it leaves the rule on some of them."""
    with EnvPool(env_fn, 1, 0) as pool:
        rule, _, _ = build_models(TrainConfig(scheme="rule", env=dict(ENV)), pool.sizes)
    agree = {}
    for margin in (0.0, 1e6):
        cfg = config(model={"planner": {"margin": margin}})
        assert teacher_meta(cfg)["planner"]["margin"] == margin
        demos = demonstrations(cfg, env_fn, tmp_path / f"m{margin}.npz", log=lambda *a: None)
        chosen = np.concatenate([rule.choose(o) for o in demos.obs.reshape(-1, 6, 8)])
        agree[margin] = (chosen == demos.actions).mean()
    assert agree[1e6] == 1.0 and agree[0.0] < 0.9


def test_the_teacher_plays_five_percent_of_the_budget_unless_told():
    assert config(teacher_episodes=0, updates=500, envs=2).demonstration_episodes == 50
    assert config(teacher_episodes=0, updates=1, envs=2).demonstration_episodes == 1
    assert config(teacher_episodes=7).demonstration_episodes == 7


def test_a_shared_file_of_another_run_is_refused_and_kept(tmp_path):
    path = tmp_path / "shared.npz"
    demonstrations(config(), env_fn, path, log=lambda *a: None)
    before = path.read_bytes()
    with pytest.raises(
        ConfigError, match=r"shared\.npz: teacher demonstrations of another run .*'seed'"
    ):
        demonstrations(config(seed=1, teacher_demos=str(path)), env_fn, path)
    assert path.read_bytes() == before
    path.write_text("not an archive")
    with pytest.raises(ConfigError, match="not a teacher demonstrations file"):
        demonstrations(config(teacher_demos=str(path)), env_fn, path)


def test_cloning_moves_the_actor_to_the_teachers_choices(tmp_path):
    cfg = config()
    demos = demonstrations(cfg, env_fn, None, log=lambda *a: None)
    actor, _, _ = build_models(cfg, (6, 8, 16, 8))
    obs, acts = torch.as_tensor(demos.obs), torch.as_tensor(demos.actions)
    before = (actor(obs).argmax(-1) == acts).float().mean().item()
    info = pretrain(actor, demos, cfg, torch.Generator().manual_seed(0), log=lambda *a: None)
    assert info["loss_after"] < info["loss_before"] - 0.3
    assert info["loss_after"] == pytest.approx(cloning_loss(actor, obs, acts).item(), abs=1e-6)
    assert info["agreement"] > before + 0.2


def test_kickstarting_changes_the_updates_and_a_run_is_a_function_of_its_config(tmp_path):
    def train(out, **kw):
        t = Trainer(config(**kw), env_fn, out=out, log=lambda *a: None, progress=False)
        rows = t.train(force=True)
        return [r["total_reward"] for r in rows], [p.detach().clone() for p in t.actor.parameters()]

    plain, p_plain = train(tmp_path / "a", teacher_weight=0.0)
    kick, p_kick = train(tmp_path / "b", teacher_weight=1.0)
    assert (tmp_path / "a" / "teacher.npz").exists()
    assert plain[0] == kick[0]  # the same cloned actor plays the first update
    assert any(not torch.equal(a, b) for a, b in zip(p_plain, p_kick, strict=True))
    # the demonstrations read back from the run's file give the same run, bit for bit
    again, p_again = train(tmp_path / "b", teacher_weight=1.0)
    assert again == kick
    assert all(torch.equal(a, b) for a, b in zip(p_kick, p_again, strict=True))


def test_a_resumed_teacher_run_gives_the_rows_of_an_uninterrupted_one(tmp_path):
    def rows(out, updates, resume=False):
        t = Trainer(
            config(updates=updates, teacher_weight=1.0, teacher_batch=16),
            env_fn,
            out=out,
            log=lambda *a: None,
            progress=False,
        )
        return [float(r["total_reward"]) for r in t.train(resume=resume, force=not resume)]

    straight = rows(tmp_path / "a", 3)
    rows(tmp_path / "b", 2)  # stopped after two updates (cloned once, at the start)
    assert rows(tmp_path / "b", 3, resume=True) == pytest.approx(straight, rel=1e-6)
    a, b = ((tmp_path / d / "metrics.csv").read_text() for d in "ab")
    assert a == b  # the same bytes


def test_the_episodes_played_in_worker_processes_are_the_bits_of_one_process():
    here = demonstrations(config(teacher_episodes=3, teacher_workers=1), env_fn, None, log=quiet)
    spread = demonstrations(config(teacher_episodes=3, teacher_workers=2), env_fn, None, log=quiet)
    assert len(here.returns) == 3 and len(set(here.returns.tolist())) == 3
    for key in ("obs", "actions", "returns"):
        a, b = getattr(here, key), getattr(spread, key)
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), key


def test_metrics_are_the_same_bytes_with_the_shared_cache_off_cold_and_warm(tmp_path, monkeypatch):
    cache = tmp_path / "cache"

    def metrics(out, **kw):
        t = Trainer(config(teacher_weight=1.0, **kw), env_fn, out=out, log=quiet, progress=False)
        t.train(force=True)
        return (out / "metrics.csv").read_bytes()

    monkeypatch.setenv(teacher.CACHE_ENV, "off")
    off = metrics(tmp_path / "off", teacher_workers=1)
    assert not cache.exists()
    monkeypatch.setenv(teacher.CACHE_ENV, str(cache))
    cold = metrics(tmp_path / "cold", teacher_workers=2)  # played in two processes, cached
    assert len(list(cache.glob("*.npz"))) == 1
    played = []
    monkeypatch.setattr(teacher, "_play", lambda *a, **k: played.append(1))
    warm = metrics(tmp_path / "warm")  # read from the cache (a played one would fail)
    other_scheme = demonstrations(config(scheme="comp1"), env_fn, None, log=quiet)
    assert off == cold == warm and not played
    assert other_scheme.meta == teacher_meta(config())  # another scheme, the same file
    # the run directory keeps its own copy: a resume needs no cache
    assert (tmp_path / "warm" / "teacher.npz").exists()


def test_a_damaged_or_foreign_cache_file_is_ignored_in_one_line_and_replaced(tmp_path):
    cfg, lines = config(teacher_episodes=1), []
    made = demonstrations(cfg, env_fn, None, log=quiet, cache=tmp_path)
    (path,) = tmp_path.glob("*.npz")
    good = path.read_bytes()

    def again():
        lines.clear()
        demos = demonstrations(cfg, env_fn, None, log=lines.append, cache=tmp_path)
        assert demos.actions.tobytes() == made.actions.tobytes()
        assert teacher._read_cached(path, path.stem, made.meta, quiet, [6, 8, 16, 8]) is not None
        return [line for line in lines if "ignored" in line]

    path.write_bytes(good[: len(good) // 2])  # truncated
    (line,) = again()
    assert line.startswith(f"teacher: cache file {path} ignored (unreadable") and "\n" not in line
    with np.load(path) as f:  # tampered: another action, the old checksum
        arrays = {k: f[k] for k in f.files}
    arrays["actions"] = (arrays["actions"] + 1) % 8
    np.savez(path, **arrays)
    assert "its checksum does not match its contents" in again()[0]
    crafted = teacher.Demonstrations(made.obs, made.actions + 8, made.returns, made.meta)
    teacher._write(path, crafted, path.stem)  # a consistent file, its actions out of range
    assert "its actions are not in [0, 8)" in again()[0]
    # a well-formed file of other inputs under this name
    demonstrations(config(teacher_episodes=1, seed=5), env_fn, None, log=quiet, cache=tmp_path)
    newest = max(tmp_path.glob("*.npz"), key=lambda p: p.stat().st_mtime_ns)
    newest.replace(path)
    assert "made for another key" in again()[0]
    assert again() == []  # replaced by a good one


def test_the_cache_key_follows_every_input_and_the_variable_moves_or_disables_it(
    tmp_path, monkeypatch
):
    def key(**kw):
        return cache_key(teacher_meta(config(**kw)), env_fn)

    assert os.environ[teacher.CACHE_ENV] == "off"  # in tests, unless a test gives a folder
    base = key()
    assert key(scheme="comp1", teacher_weight=3.0, updates=9) == base  # not what the teacher plays
    changed = [
        key(seed=1),
        key(teacher_episodes=3),
        key(model={"planner": {"samples": 3}}),
        key(env=dict(ENV, w_d=0.2)),
    ]
    assert len({base, *changed}) == 5
    monkeypatch.setenv(teacher.CACHE_ENV, "off")
    assert resolve_cache_dir() is None and resolve_cache_dir(tmp_path) == tmp_path
    monkeypatch.setenv(teacher.CACHE_ENV, str(tmp_path / "d"))
    assert resolve_cache_dir() == tmp_path / "d"
    monkeypatch.delenv(teacher.CACHE_ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert resolve_cache_dir() == tmp_path / "qmarl-factory" / "teacher-demos"


def test_the_key_hashes_the_environments_loaded_modules_not_its_other_tools(tmp_path, monkeypatch):
    # an environment package with a module its environment runs and a tool it never loads
    pkg = tmp_path / "fakeenv"
    pkg.mkdir()
    for name in ("__init__", "used", "tool"):
        (pkg / f"{name}.py").write_text(f"NAME = {name!r}\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    import importlib

    importlib.import_module("fakeenv.used")
    digest = teacher._code_digest.__wrapped__
    base = digest("fakeenv", "")
    (pkg / "tool.py").write_text("NAME = 'edited'\n")
    assert digest("fakeenv", "") == base  # not loaded: not what plays the demonstrations
    (pkg / "used.py").write_text("NAME = 'edited'\n")
    assert digest("fakeenv", "") != base
    for name in ("fakeenv", "fakeenv.used"):
        monkeypatch.delitem(sys.modules, name)


def quiet(*args):
    pass


@pytest.mark.parametrize(
    ("kw", "msg"),
    [
        ({"teacher": "oracle"}, "key 'teacher': must be one of none, planner"),
        ({"scheme": "rule"}, "key 'teacher': scheme rule does not learn"),
        ({"teacher_episodes": -1}, "key 'teacher_episodes': must be >= 0"),
        ({"teacher_weight": -1.0}, "key 'teacher_weight': must be a finite number >= 0"),
        ({"teacher_temperature": 0.0}, "key 'teacher_temperature': must be a finite number > 0"),
        ({"teacher_temperature": float("nan")}, "key 'teacher_temperature': must be a finite"),
    ],
)
def test_bad_teacher_options_name_their_key(kw, msg):
    with pytest.raises(ConfigError, match=msg):
        config(**kw)


def test_cloning_at_a_temperature_sharpens_the_policy_to_the_teachers_choices_to_its_power():
    """Eq. BC_T: the minimiser of the cross-entropy of softmax(logits / T) over free logits is
    pi = softmax(logits) proportional to p*^T, p* the labels' frequencies; T = 1 is the plain
    cross-entropy, bit for bit."""
    labels = torch.tensor([0] * 6 + [1] * 3 + [2] * 1)  # p* = (0.6, 0.3, 0.1)
    logits = torch.randn(10, 3, generator=torch.Generator().manual_seed(0))
    plain = -torch.log_softmax(logits, -1).gather(1, labels[:, None]).mean()
    assert torch.equal(cloning.cloning_loss_of_logits(logits, labels), plain)
    assert torch.equal(cloning.cloning_loss_of_logits(logits, labels, 1.0), plain)
    p_star = torch.tensor([0.6, 0.3, 0.1], dtype=torch.float64)
    for temp in (1.0, 2.0, 4.0):
        free = torch.zeros(3, dtype=torch.float64, requires_grad=True)
        opt = torch.optim.LBFGS([free], max_iter=200, tolerance_grad=1e-12, tolerance_change=0)

        def step(free=free, opt=opt, temp=temp):
            opt.zero_grad()
            loss = cloning.cloning_loss_of_logits(free.expand(10, 3), labels, temp)
            loss.backward()
            return loss

        opt.step(step)
        pi = torch.softmax(free.detach(), -1)
        assert torch.allclose(pi, p_star**temp / (p_star**temp).sum(), atol=1e-6), (temp, pi)
    assert pi[0] > 0.94  # T = 4: the teacher's mode, 0.6 of its choices, 94 % of the time


def test_a_temperature_above_one_clones_a_sharper_actor(tmp_path):
    cfg, hot = config(), config(teacher_temperature=3.0)
    demos = demonstrations(cfg, env_fn, None, log=lambda *a: None)
    obs = torch.as_tensor(demos.obs)

    def cloned(c):
        actor, _, _ = build_models(c, (6, 8, 16, 8))
        pretrain(actor, demos, c, torch.Generator().manual_seed(0), log=lambda *a: None)
        with torch.no_grad():
            return torch.softmax(actor(obs), -1).max(-1).values.mean().item()

    assert cloned(hot) > cloned(cfg) + 0.05  # sharper: more weight on each decision's mode


def test_the_runs_temperature_reaches_pretraining_and_kickstarting(tmp_path, monkeypatch):
    from qmarl.learn import losses

    seen = {"pretrain": [], "kickstart": []}

    def recording(where, inner):
        def f(logits, actions, temperature=1.0):
            seen[where].append(temperature)
            return inner(logits, actions, temperature)

        return f

    plain = cloning.cloning_loss_of_logits
    monkeypatch.setattr(cloning, "cloning_loss_of_logits", recording("pretrain", plain))
    monkeypatch.setattr(losses, "cloning_loss_of_logits", recording("kickstart", plain))
    cfg = config(teacher_temperature=2.5, teacher_weight=1.0, updates=1)
    Trainer(cfg, env_fn, out=tmp_path, log=lambda *a: None, progress=False).train(force=True)
    assert len(seen["pretrain"]) >= cfg.teacher_steps and len(seen["kickstart"]) >= cfg.epochs
    assert set(seen["pretrain"]) == set(seen["kickstart"]) == {2.5}


def test_one_forward_over_the_batch_and_the_demonstrations_is_the_two_passes():
    """Kickstarting's actor loss takes the update's batch and the cloning minibatch in one call
    of the actor (losses.ActorLoss._logits): the logits and the loss's gradient are the two
    separate passes' to float rounding."""
    from qmarl.config import apply_overrides, default_config_path, load_config
    from qmarl.learn.cloning import cloning_loss_of_logits, demo_prior, minibatch
    from qmarl.learn.losses import ActorLoss
    from qmarl.run.envpool import env_sizes

    cfg = apply_overrides(load_config(default_config_path("proposed")), ['env.drive="abstract"'])
    env = env_fn()
    sizes = env_sizes(env)
    env.close()
    actor, _, _ = build_models(cfg, sizes)
    rng = np.random.default_rng(0)
    obs = torch.as_tensor(rng.random((360, sizes[1])), dtype=torch.float32)
    dobs = torch.as_tensor(rng.random((900, sizes[1])), dtype=torch.float32)
    dact = torch.as_tensor(rng.integers(0, sizes[3], 900))
    loss = ActorLoss(cfg, actor, None, demos=(dobs, dact), gen=torch.Generator().manual_seed(1))
    demos = minibatch(loss.demos, 256, torch.Generator().manual_seed(2))
    prior = demo_prior(actor, obs)
    assert prior is not None  # (the default actor has the rule as a prior)

    def grads(one_pass: bool):
        actor.zero_grad()
        if one_pass:
            logits, demo_logits = loss._logits(obs, prior, demos)
        else:
            logits, demo_logits = actor(obs, prior=prior), actor(demos[0], prior=demos[2])
        total = logits.square().mean() + cloning_loss_of_logits(demo_logits, demos[1])
        total.backward()
        return logits, demo_logits, [p.grad.clone() for p in actor.parameters()]

    calls = []
    hook = actor.register_forward_hook(lambda *a: calls.append(1))
    one = grads(True)
    assert len(calls) == 1  # (one call of the actor for both batches)
    hook.remove()
    two = grads(False)
    for a, b in zip(one[:2], two[:2], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    for a, b in zip(one[2], two[2], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)
    assert any(g.abs().max() > 0 for g in one[2])


def test_dagger_spreads_its_episodes_evenly_over_the_updates():
    from qmarl.learn.dagger import dagger_updates

    assert dagger_updates(4, 2) == [0, 2]
    assert dagger_updates(500, 4) == [99, 199, 299, 399]
    assert dagger_updates(3, 5) == [0, 1]  # (more episodes than updates: one per update at most)
    assert dagger_updates(10, 0) == []


def test_dagger_labels_the_actors_own_states_with_the_planners_choices(tmp_path):
    """``teacher_dagger`` episodes: the actor drives, the planner labels every state it visits,
    the labels join the kickstarting batch; a run stopped and resumed keeps them (the same
    metrics.csv bytes as one that was not)."""
    from dataclasses import replace

    from qmarl.learn.teacher import _planner_policy

    cfg = config(
        updates=4,
        teacher_weight=1.0,
        teacher_batch=16,
        teacher_dagger=2,
        model={"comp2": {"prior": "rule"}},  # (the defaults' residual policy: its prior too)
    )
    t = Trainer(cfg, env_fn, out=tmp_path / "a", log=quiet, progress=False)
    t.train(force=True)
    n, rounds = 6, ENV["episode_rounds"]
    own = cfg.demonstration_episodes * rounds * n
    assert len(t.actor_loss.demos[0]) == len(t.actor_loss.demos[1]) == own + 2 * rounds * n
    assert len(t.actor_loss.demos[2]) == own + 2 * rounds * n  # (the rule prior of each)
    # the first label of iteration 1 is what a fresh planner of that iteration chooses in the
    # state its episode was reset to
    with EnvPool(env_fn, 1, 0) as pool:
        planner = _planner_policy(replace(cfg, seed=cfg.seed * 1009 + 1), pool.sizes).actor
        seed = teacher.teacher_seed(cfg, cfg.demonstration_episodes + 1)
        obs, _ = pool.reset([seed])
        first = planner.plan(pool.local_envs()[0], obs.reshape(n, -1))
    np.testing.assert_array_equal(t.dagger.labels[1][:n], first)
    np.testing.assert_array_equal(t.dagger.obs[1][:n], obs.reshape(n, -1))

    class StopAfterTwo:
        def on_train_start(self, trainer, start):
            pass

        def on_update_end(self, trainer, update, row):
            if update == 1:
                trainer._stop_signal = "test"

        def on_train_end(self, trainer, rows):
            pass

    stopped = Trainer(cfg, env_fn, out=tmp_path / "b", log=quiet, progress=False)
    stopped.callbacks.append(StopAfterTwo())
    assert len(stopped.train(force=True)) == 2
    resumed = Trainer(cfg, env_fn, out=tmp_path / "b", log=quiet, progress=False)
    resumed.train(resume=True)
    assert len(resumed.dagger.obs) == 2
    a, b = ((tmp_path / d / "metrics.csv").read_text() for d in "ab")
    assert a == b


def test_dagger_needs_a_teacher_and_its_weight():
    with pytest.raises(ConfigError, match="teacher_dagger"):
        config(teacher_weight=0.0, teacher_dagger=2)
    with pytest.raises(ConfigError, match="teacher_dagger"):
        config(teacher="none", teacher_dagger=2)
