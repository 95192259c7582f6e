"""Start-up is a feature: ``qmarl --help``/``--version`` and ``import factory3d`` load nothing heavy,
and the GL backend is still chosen before a subcommand imports MuJoCo."""

import json
import os
import re
import subprocess
import sys

import pytest

import qmarl
from qmarl.cli import COMMANDS

HEAVY = ("factory3d", "mujoco", "torch", "numba", "dm_control", "scipy", "matplotlib")

# runs qmarl's main() on argv in a fresh interpreter; prints its exit code, stdout and the heavy
# packages it loaded, as JSON
_MAIN = """
import contextlib, io, json, sys
from qmarl.cli import main
out = io.StringIO()
with contextlib.redirect_stdout(out):
    try:
        code = main({argv!r})
    except SystemExit as exc:
        code = exc.code
heavy = sorted({{m.split('.')[0] for m in sys.modules}} & set({heavy!r}))
print(json.dumps({{"code": code, "stdout": out.getvalue(), "heavy": heavy}}))
"""


def _run_main(argv: list[str]) -> dict:
    code = _MAIN.format(argv=argv, heavy=HEAVY)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout)


def _command_names() -> list[str]:
    return [module.__name__.rsplit(".", 1)[1] for module in COMMANDS]


def test_help_prints_usage_and_every_subcommand_without_heavy_imports():
    res = _run_main(["--help"])
    assert res["code"] == 0
    assert res["stdout"].startswith("usage: qmarl")
    for name in _command_names():
        assert re.search(rf"^    {name}\b", res["stdout"], re.MULTILINE), name
    assert res["heavy"] == []


def test_version_prints_the_version_without_heavy_imports():
    res = _run_main(["--version"])
    assert res["code"] == 0
    assert res["stdout"] == f"qmarl-factory {qmarl.__version__}\n"
    assert res["heavy"] == []


@pytest.mark.parametrize("command", _command_names())
def test_subcommand_help_loads_nothing_heavy(command):
    res = _run_main([command, "--help"])
    assert res["code"] == 0
    assert res["stdout"].startswith(f"usage: qmarl {command}")
    assert res["heavy"] == []


def test_console_entry_points_print_usage_and_version():
    help_ = subprocess.run(
        [sys.executable, "-m", "qmarl", "--help"], capture_output=True, text=True
    )
    assert help_.returncode == 0 and help_.stdout.startswith("usage: qmarl")
    ver = subprocess.run(
        [sys.executable, "-m", "qmarl", "--version"], capture_output=True, text=True
    )
    assert ver.returncode == 0
    assert ver.stdout.strip() == f"qmarl-factory {qmarl.__version__}"


def _json_of(code: str) -> dict:
    """What ``code`` prints as JSON, run in a fresh interpreter with no GL backend chosen."""
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout)


def test_import_factory3d_chooses_gl_but_loads_its_exports_on_first_use():
    code = (
        "import json, os, sys\n"
        "import factory3d\n"
        f"light = sorted({{m.split('.')[0] for m in sys.modules}} & set({HEAVY!r}) - {{'factory3d'}})\n"
        "gl = [factory3d.gl_backend(), os.environ.get('MUJOCO_GL')]\n"
        "from factory3d import *\n"
        "names = {n: type(globals()[n]).__name__ for n in factory3d.__all__}\n"
        "loaded = sorted({m.split('.')[0] for m in sys.modules})\n"
        "print(json.dumps({'light': light, 'gl': gl, 'names': names, 'loaded': loaded}))\n"
    )
    res = _json_of(code)
    assert res["light"] == []
    backend, env_gl = res["gl"]
    assert backend in ("egl", "osmesa") and env_gl == backend
    # every export resolves (lazily) to the real object ...
    assert res["names"]["make_env"] == "function"
    assert res["names"]["FactoryEnv"] == res["names"]["Scenario"] == "type"
    assert res["names"]["CACHE_ENV"] == "str"
    # ... which loads MuJoCo, but never the learner
    assert "mujoco" in res["loaded"]
    assert "torch" not in res["loaded"] and "qmarl" not in res["loaded"]


def test_unknown_factory3d_attribute_is_an_attribute_error():
    import factory3d

    assert factory3d.make_env is factory3d.env.factory_env.make_env
    assert (
        factory3d.floorplan.planner.__name__ == "factory3d.floorplan.planner"
    )  # submodules still resolve
    with pytest.raises(AttributeError, match="no_such_thing"):
        _ = factory3d.no_such_thing


def test_a_subcommand_that_imports_mujoco_first_still_gets_the_gl_backend():
    """``main`` imports factory3d (which sets MUJOCO_GL) before it runs any subcommand, so a
    subcommand may import mujoco before factory3d (as ``qmarl demo`` does)."""
    code = (
        "import json, os, sys\n"
        "seen = []\n"
        "class Spy:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'mujoco' and not seen:\n"
        "            seen.append(os.environ.get('MUJOCO_GL'))\n"
        "sys.meta_path.insert(0, Spy())\n"
        "import qmarl.cli.circuit\n"
        "def run(args):\n"
        "    import mujoco  # noqa: F401\n"
        "    return 0\n"
        "qmarl.cli.circuit.run = run  # registered by build_parser, which main calls\n"
        "from qmarl.cli import main\n"
        "code = main(['circuit'])\n"
        "import factory3d\n"
        "print(json.dumps({'code': code, 'seen': seen, 'backend': factory3d.gl_backend()}))\n"
    )
    res = _json_of(code)
    assert res["code"] == 0
    assert res["backend"] in ("egl", "osmesa")
    assert res["seen"] == [res["backend"]]


_COMPILE = """
import json, os, sqlite3, sys
import factory3d
from factory3d.fleet import tick
from qmarl.cli.common import compile_physics
from qmarl.config import TrainConfig
before = len(tick.track.signatures)
compile_physics(TrainConfig(env={"drive": "planar", "episode_rounds": 2}))
path = os.environ["QMARL_PHYSICS_CACHE"]
rows = sqlite3.connect(path).execute("SELECT COUNT(*) FROM rounds").fetchone()[0] if os.path.exists(path) else 0
print(json.dumps({"before": before, "after": len(tick.track.signatures), "rows": rows}))
"""


def test_the_kernels_are_compiled_before_the_forks_and_nothing_is_cached(tmp_path):
    """``compile_physics`` (called by ``qmarl train`` and ``qmarl demo`` before they fork
    workers) drives one round in this process, so the kernels are compiled here once; with the
    physics cache off, so the cache it would otherwise fill gets no row."""
    env = os.environ | {"QMARL_PHYSICS_CACHE": str(tmp_path / "rounds.sqlite")}
    out = subprocess.run([sys.executable, "-c", _COMPILE], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    facts = json.loads(out.stdout.splitlines()[-1])
    assert facts["before"] == 0 and facts["after"] >= 1
    assert facts["rows"] == 0
