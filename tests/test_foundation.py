"""The packages install, the CLI runs, and headless rendering works."""

import os
import subprocess
import sys

import pytest


def test_packages_import_and_share_version():
    import factory3d
    import qmarl

    assert factory3d.__version__ == qmarl.__version__


def test_factory_does_not_import_torch_or_qmarl():
    code = (
        "import sys, factory3d; "
        "print(any(m.split('.')[0] in ('torch', 'qmarl') for m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_cli_help_and_version_run_as_subprocess():
    help_ = subprocess.run(
        [sys.executable, "-m", "qmarl", "--help"], capture_output=True, text=True
    )
    assert help_.returncode == 0 and "usage: qmarl" in help_.stdout and "demo" in help_.stdout
    ver = subprocess.run(
        [sys.executable, "-m", "qmarl", "--version"], capture_output=True, text=True
    )
    assert ver.returncode == 0 and ver.stdout.startswith("qmarl-factory ")


def test_gl_backend_is_chosen_before_mujoco_import():
    import factory3d

    assert factory3d.gl_backend() in ("egl", "osmesa")
    assert os.environ["MUJOCO_GL"] == factory3d.gl_backend()


def test_gl_selection_falls_back_and_reports_missing_libraries(monkeypatch):
    from factory3d.render import gl

    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setenv("PYOPENGL_PLATFORM", "")  # records the original value for teardown
    monkeypatch.delenv("PYOPENGL_PLATFORM")
    monkeypatch.setattr(gl, "egl_device_count", lambda: 0)
    monkeypatch.setattr(gl, "osmesa_available", lambda: True)
    monkeypatch.setattr(gl, "_state", {"backend": None, "reason": None})
    assert gl.configure_gl() == "osmesa"
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setattr(gl, "osmesa_available", lambda: False)
    monkeypatch.setattr(gl, "_state", {"backend": None, "reason": None})
    assert gl.configure_gl() is None
    with pytest.raises(gl.GLBackendError, match="libosmesa6"):
        gl.require_gl()


def test_tiny_scene_renders_non_black_offscreen():
    import mujoco

    import factory3d  # noqa: F401  (sets MUJOCO_GL)

    xml = """<mujoco><worldbody><light pos='0 0 3'/>
      <geom type='plane' size='2 2 .1' rgba='.5 .5 .5 1'/>
      <geom type='sphere' pos='0 0 .5' size='.5' rgba='1 0 0 1'/></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    with mujoco.Renderer(model, 64, 64) as renderer:
        renderer.update_scene(data)
        frame = renderer.render()
    assert frame.shape == (64, 64, 3)
    assert frame.mean() > 10 and frame[..., 0].max() > 200  # lit, and the red sphere shows
