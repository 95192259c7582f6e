"""The seams between the packages: what factory3d reports is what qmarl reads, and qmarl's
learning code (everything outside ``qmarl.cli``) never imports the factory."""

import ast
import pkgutil
import subprocess
import sys
from pathlib import Path

import numpy as np

import factory3d
import qmarl
from qmarl.metrics import EPISODE_KEYS, ROUND_KEYS, TABLE4_KEYS, TABLE4_LABELS


def test_table_iv_keys_are_the_same_list_in_both_packages():
    assert tuple(factory3d.TABLE4) == TABLE4_KEYS == tuple(TABLE4_LABELS)


def test_reward_terms_are_the_same_list_in_both_packages_and_sum_to_the_share():
    from factory3d.env.logistics import REWARD_TERMS as FACTORY_TERMS
    from qmarl.models.codec import REWARD_TERMS

    assert FACTORY_TERMS == REWARD_TERMS
    env = factory3d.make_env("lcd_factory", seed=3, episode_rounds=2)
    env.reset(seed=3)
    _, rewards, _, _, infos = env.step({a: 5 for a in env.agents})
    shares = [infos[a]["reward_share"] for a in env.possible_agents]
    terms = [sum(infos[a]["reward_terms"].values()) for a in env.possible_agents]
    first = env.possible_agents[0]
    assert tuple(infos[first]["reward_terms"]) == REWARD_TERMS
    np.testing.assert_allclose(terms, shares, atol=1e-9)
    assert abs(sum(shares) - rewards[first]) < 1e-9
    # the delay term is w_d u^d: every trip costs time
    assert all(infos[a]["reward_terms"]["delay"] < 0 for a in env.possible_agents)


def test_env_infos_carry_every_key_the_learner_reads():
    env = factory3d.make_env("lcd_factory", seed=3, episode_rounds=2)
    env.reset(seed=3)
    rounds = []
    while env.agents:
        *_, infos = env.step({a: 3 for a in env.agents})
        rounds.append(infos)
    for infos in rounds:
        for agent, info in infos.items():
            missing = set(ROUND_KEYS) - set(info["factory"])
            assert not missing, (agent, missing)
    episode = rounds[-1]["amr_0"]["factory"]["episode"]
    assert not set(EPISODE_KEYS) - set(episode)
    # every Table IV total is a finite number the learner can average
    assert all(np.isfinite(float(episode[k])) for k in TABLE4_KEYS)


def _learning_modules() -> list[str]:
    names = []
    for m in pkgutil.walk_packages(qmarl.__path__, "qmarl."):
        if m.name == "qmarl.__main__" or m.name == "qmarl.cli" or m.name.startswith("qmarl.cli."):
            continue
        names.append(m.name)
    return names


def test_learning_code_does_not_import_the_factory_when_loaded():
    modules = _learning_modules()
    assert "qmarl.learn.trainer" in modules and "qmarl.reproduce.orchestrate" in modules
    code = (
        "import importlib, sys\n"
        f"for name in {modules!r}:\n"
        "    importlib.import_module(name)\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] == 'factory3d'))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "[]"


def test_learning_code_has_no_factory_import_anywhere_in_its_source():
    """Also imports inside functions, which loading the modules would not run."""
    root = Path(qmarl.__file__).parent
    offenders = []
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root)
        if rel.parts[0] == "cli" or rel.name == "__main__.py":
            continue
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module or ""]
            else:
                continue
            offenders += [f"{rel}:{node.lineno}" for n in names if n.split(".")[0] == "factory3d"]
    assert offenders == []
