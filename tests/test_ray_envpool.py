"""Environment workers on Ray: the same bits as local workers, a killed worker is replaced and
its environments rebuilt from their seeds, a worker that keeps dying stops the run with one
line and a checkpoint the run resumes from. One local Ray instance (2 CPUs) for the module."""

import functools
import os
import signal
import sys
import time

import numpy as np
import pytest
from cli_helpers import tiny_train

ray = pytest.importorskip("ray")

import factory3d  # noqa: E402
from qmarl.cli import main  # noqa: E402
from qmarl.config import TrainConfig  # noqa: E402
from qmarl.errors import QmarlError  # noqa: E402
from qmarl.learn.trainer import Trainer  # noqa: E402
from qmarl.run.envpool import EnvPool, init_ray  # noqa: E402

# the Ray workers unpickle this module's env constructors by value (tests/ is not importable
# there)
ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])

ABSTRACT = functools.partial(factory3d.make_env, "lcd_factory", drive="abstract", episode_rounds=3)


class Dies:
    """An environment whose worker process dies at its first step after a reset with ``seed``
    while ``marker`` exists (``once``: the marker goes with it, so the replacement survives)."""

    def __init__(self, marker: str, seed: int, once: bool):
        self.env, self.marker, self.target, self.once = ABSTRACT(), marker, seed, once
        self.seed = None

    def __getattr__(self, name):
        return getattr(self.env, name)

    def reset(self, seed=None, options=None):
        self.seed = seed
        return self.env.reset(seed=seed, options=options)

    def step(self, actions):
        if self.seed == self.target and os.path.exists(self.marker):
            if self.once:
                os.remove(self.marker)
            os._exit(1)
        return self.env.step(actions)


def dies(marker: str, seed: int, once: bool):
    return Dies(marker, seed, once)


class Hangs(Dies):
    """An environment whose worker hangs (sleeps for an hour) at its first step after a reset
    with ``seed`` while ``marker`` exists; the marker goes with it, so the replacement answers."""

    def step(self, actions):
        if self.seed == self.target and os.path.exists(self.marker):
            os.remove(self.marker)
            time.sleep(3600)
        return self.env.step(actions)


def hangs(marker: str, seed: int):
    return Hangs(marker, seed, True)


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    _, started = init_ray("", num_cpus=2)
    yield
    if started:
        ray.shutdown()


def _same(a, b) -> None:
    for x, y in zip(a, b, strict=True):
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and np.array_equal(x, y)
        else:
            assert x == y


def test_ray_workers_write_the_same_metrics_as_local_workers(tmp_path):
    csv = {}
    for name, extra in {
        "inproc": [],
        "local": ["--workers", "2"],
        "ray": ["--workers", "2", "--backend", "ray"],
    }.items():
        args = tiny_train("proposed", tmp_path / name, "--drive", "abstract", "--envs", "2")
        assert main([*args, "--updates", "3", *extra]) == 0
        csv[name] = (tmp_path / name / "metrics.csv").read_bytes()
    assert csv["inproc"] == csv["local"] == csv["ray"] and csv["ray"].count(b"\n") == 4


def test_a_killed_ray_worker_is_replaced_and_the_episode_goes_on_with_the_same_bits():
    rng = np.random.default_rng(3)
    local = EnvPool(ABSTRACT, 4, 0)
    remote = EnvPool(ABSTRACT, 4, 2, backend="ray")
    try:
        seeds = [11, 12, 13, 14]
        _same(local.reset(seeds), remote.reset(seeds))
        before = remote.worker_pids()
        for step in range(3):
            if step == 1:  # mid-episode: worker 0's environments 0 and 2 have stepped once
                os.kill(before[0], signal.SIGKILL)
            actions = rng.integers(0, local.n_actions, (4, local.n_agents))
            _same(local.step(actions), remote.step(actions))
        after = remote.worker_pids()
        assert after[0] != before[0] and after[1] == before[1]
        assert remote.runner.replaced == 1
    finally:
        local.close()
        remote.close()


def test_a_worker_that_keeps_dying_stops_the_run_with_a_checkpoint_to_resume(tmp_path):
    quiet = {"log": lambda *a: None, "progress": False}
    cfg = dict(scheme="comp2", updates=3, envs=2, seed=0, env={"drive": "abstract"})
    full = tmp_path / "full"
    Trainer(TrainConfig(**cfg), ABSTRACT, out=full, **quiet).train()
    # update 2 resets environment 0 with seed 2; its worker dies at that episode's first step,
    # and again in each replacement, until the worker has no restarts left
    marker = tmp_path / "die"
    marker.write_text("")
    ray_cfg = TrainConfig(**cfg, workers=2, backend="ray")
    run = tmp_path / "run"
    with pytest.raises(QmarlError, match=r"worker 0 .*no restarts left.*--resume") as err:
        Trainer(ray_cfg, functools.partial(dies, str(marker), 2, False), out=run, **quiet).train()
    assert "\n" not in str(err.value)
    rows = (run / "metrics.csv").read_text().splitlines()
    assert len(rows) == 2  # the header and update 1, whose checkpoint is written
    marker.unlink()
    Trainer(ray_cfg, ABSTRACT, out=run, **quiet).train(resume=True)
    assert (run / "metrics.csv").read_bytes() == (full / "metrics.csv").read_bytes()
    # a worker that dies once is replaced and the run gives the same bits
    marker.write_text("")
    once = tmp_path / "once"
    Trainer(ray_cfg, functools.partial(dies, str(marker), 2, True), out=once, **quiet).train()
    assert not marker.exists()  # it did die
    assert (once / "metrics.csv").read_bytes() == (full / "metrics.csv").read_bytes()


def test_a_hung_ray_worker_is_taken_for_dead_after_worker_timeout_and_replaced(tmp_path):
    marker = tmp_path / "hang"
    marker.write_text("")
    rng = np.random.default_rng(5)
    local = EnvPool(ABSTRACT, 2, 0)
    remote = EnvPool(
        functools.partial(hangs, str(marker), 21), 2, 2, backend="ray", worker_timeout=3.0
    )
    try:
        _same(local.reset([20, 21]), remote.reset([20, 21]))
        before = remote.worker_pids()
        for _ in range(2):  # worker 1 hangs at the first step: 3 s later it is replaced
            actions = rng.integers(0, local.n_actions, (2, local.n_agents))
            _same(local.step(actions), remote.step(actions))
        assert not marker.exists()  # it did hang
        after = remote.worker_pids()
        assert after[0] == before[0] and after[1] != before[1]
        assert remote.runner.replaced == 1
    finally:
        local.close()
        remote.close()


@pytest.mark.parametrize(
    "flags,message",
    [
        (["--backend", "ray"], "needs workers >= 1"),
        (["--backend", "cloud", "--workers", "1"], "must be local or ray"),
        (["--ray-address", "auto", "--workers", "1"], "set backend = ray too"),
        (["--backend", "ray", "--workers", "1", "--ray-address", "nohost"], "host:port"),
    ],
)
def test_bad_backend_flags_are_one_line_errors(tmp_path, capfd, flags, message):
    capfd.readouterr()
    args = tiny_train("proposed", tmp_path / "r", "--drive", "abstract")
    assert main([*args, *flags]) == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not (tmp_path / "r").exists()


def test_a_ray_address_nothing_answers_is_refused_in_one_line(tmp_path):
    import subprocess

    from qmarl.serve.client import free_port

    out = tmp_path / "r"
    args = tiny_train("proposed", out, "--drive", "abstract", "--workers", "1", "--backend", "ray")
    address = f"127.0.0.1:{free_port()}"
    r = subprocess.run(
        [sys.executable, "-m", "qmarl", *args, "--ray-address", address],
        capture_output=True,
        text=True,
        timeout=300,
    )
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert f"--ray-address '{address}': no Ray head answers there" in lines[0]
    assert not out.exists()


def test_more_workers_than_the_cluster_has_cpus_is_refused_not_a_hang():
    with pytest.raises(QmarlError, match=r"has 2 CPU\(s\); 3 environment workers need one each"):
        EnvPool(ABSTRACT, 3, 3, backend="ray")
