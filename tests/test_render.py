"""Offscreen rendering: frames with the fleet in them, a decodable video, plan pictures."""

import os
import re
import subprocess
import sys

import numpy as np
import pytest

import factory3d
from factory3d.palette import amr_colors
from factory3d.render import gl


def _render_in_subprocess(backend: str, tmp_path) -> np.ndarray:
    """Each GL backend needs its own process (MUJOCO_GL is read once, at import)."""
    code = (
        "import numpy as np, factory3d\n"
        "env = factory3d.make_env('lcd_factory', render_mode='rgb_array', n_amrs=6, seed=0)\n"
        "env.reset(seed=0)\n"
        "r = factory3d.FactoryRenderer(env, 160, 120, 'top')\n"
        f"np.save({str(tmp_path / 'f.npy')!r}, r.frame(env))\n"
    )
    env = dict(os.environ, MUJOCO_GL=backend)
    env.pop("PYOPENGL_PLATFORM", None)
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr[-2000:]
    return np.load(tmp_path / "f.npy")


@pytest.mark.parametrize("backend", ["egl", "osmesa"])
def test_frames_render_on_each_gl_backend(backend, tmp_path):
    if backend == "egl" and gl.egl_device_count() == 0:
        pytest.skip("libEGL has no device on this machine")
    if backend == "osmesa" and not gl.osmesa_available():
        pytest.skip("libOSMesa is not installed (apt-get install libosmesa6)")
    frame = _render_in_subprocess(backend, tmp_path)
    assert frame.shape == (120, 160, 3)
    assert frame.std() > 20  # not blank


def test_frame_shows_every_amr_colour_and_the_side_panel():
    env = factory3d.make_env("lcd_factory", render_mode="rgb_array", seed=0)
    env.reset(seed=0)
    renderer = factory3d.FactoryRenderer(env, 320, 240, "top")
    frame = renderer.frame(env)
    view = frame[:, : renderer.view_width]
    from matplotlib.colors import rgb_to_hsv

    hsv = rgb_to_hsv(view / 255.0)
    for rgba in amr_colors(env.n):
        h, s_, _ = rgb_to_hsv(np.asarray(rgba[:3]))
        dh = np.minimum(np.abs(hsv[..., 0] - h), 1 - np.abs(hsv[..., 0] - h))
        close = ((dh < 0.03) & (hsv[..., 1] > 0.5) & (hsv[..., 2] > 0.25)).sum()
        assert close >= 3, f"AMR colour hue {h:.2f} not visible in the 3-D view"
    panel = frame[:, renderer.view_width :]
    assert 0 < renderer.panel_width == panel.shape[1] and np.median(panel) < 60  # dark panel
    texts = [b[4] for b in renderer.label_boxes]
    assert "round 1/30" in texts and any(t.startswith("W1 ") for t in texts)
    assert env.render().shape == (480, 640, 3)


def _frames_of_a_crowded_round(scenario: str, n_amrs: int, size=(640, 480)):
    """Frames (and their label boxes) of a round that sends the whole fleet to one dock."""
    env = factory3d.make_env(
        scenario, render_mode="rgb_array", frame_interval=4.0, n_amrs=n_amrs, seed=0
    )
    env.reset(seed=0)
    renderer = factory3d.FactoryRenderer(env, *size)
    env.set_renderer(renderer)
    seen = []
    renderer.sink = lambda img: seen.append((img, list(renderer.label_boxes)))
    renderer.capture(env, 0.0)
    qc_to_w1 = env.encode_action(0, 1, 1)
    env.step({a: qc_to_w1 for a in env.agents})
    return renderer, seen


@pytest.mark.parametrize("scenario,n_amrs", [("lcd_factory", 6), ("lcd_factory_xl", 24)])
def test_labels_lie_inside_the_frame_and_never_overlap(scenario, n_amrs):
    renderer, seen = _frames_of_a_crowded_round(scenario, n_amrs)
    assert len(seen) > 5
    for img, boxes in seen:
        assert img.shape == (renderer.height, renderer.width, 3)
        panel_rows = [b for b in boxes if b[0] >= renderer.view_width]
        tags = [b for b in boxes if b[0] < renderer.view_width]
        assert len(panel_rows) >= n_amrs  # one row per AMR, plus header and warehouses
        assert len(tags) >= 1
        for x0, y0, x1, y1, text in boxes:
            assert 0 <= x0 < x1 <= renderer.width and 0 <= y0 < y1 <= renderer.height, text
        for i, a in enumerate(boxes):
            for b in boxes[i + 1 :]:
                apart = a[2] <= b[0] or b[2] <= a[0] or a[3] <= b[1] or b[3] <= a[1]
                assert apart, f"labels {a[4]!r} and {b[4]!r} overlap: {a[:4]} {b[:4]}"
        for _, _, x1, _, text in tags:  # tags stay in the 3-D view, off the panel
            assert x1 <= renderer.view_width, text


def test_panel_shows_round_clock_reward_and_every_amr():
    renderer, seen = _frames_of_a_crowded_round("lcd_factory", 6)
    texts = [b[4] for b in seen[-1][1]]
    assert "round 1/30" in texts and any(t.startswith("reward ") for t in texts)
    assert any(t.startswith("clock 0:0") for t in texts)
    rows = [t for t in texts if t.split()[0].isdigit() and "kg" in t and "/" not in t]
    assert len(rows) == 6 and all(t.endswith("W1") for t in rows)
    assert texts.count("QC") == 6


def test_env_render_is_none_without_rgb_array():
    env = factory3d.make_env("lcd_factory")
    env.reset(seed=0)
    assert env.render() is None


def test_frames_are_taken_at_the_sim_time_interval():
    env = factory3d.make_env(
        "lcd_factory", render_mode="rgb_array", frame_interval=1.0, n_amrs=2, seed=0
    )
    env.reset(seed=0)
    frames = []
    env._get_renderer().sink = frames.append
    _, _, _, _, infos = env.step({a: 0 for a in env.agents})
    sim = infos["amr_0"]["factory"]["sim_time"]
    assert abs(len(frames) - (int(sim) + 1)) <= 1


def test_unknown_camera_and_bad_quality_are_refused():
    env = factory3d.make_env("lcd_factory", render_mode="rgb_array")
    with pytest.raises(factory3d.ScenarioError, match="unknown camera 'side'"):
        factory3d.FactoryRenderer(env, 64, 64, "side")
    with pytest.raises(factory3d.ScenarioError, match="AMR index"):
        factory3d.FactoryRenderer(env, 64, 64, "follow:9")
    with pytest.raises(factory3d.ScenarioError, match="quality"):
        factory3d.FactoryRenderer(env, 64, 64, "top", quality="ultra")
    assert set(factory3d.camera_names(env)) >= {"overview", "top", "follow:0", "dock:W1", "dock:qc"}


def test_every_camera_preset_renders():
    env = factory3d.make_env("lcd_factory", render_mode="rgb_array", seed=0)
    env.reset(seed=0)
    for name in factory3d.camera_names(env):
        frame = factory3d.FactoryRenderer(env, 96, 72, name).frame(env)
        assert frame.std() > 10, name


def test_debug_image_on_time_out(tmp_path):
    env = factory3d.make_env("lcd_factory", n_amrs=2, debug_dir=str(tmp_path / "debug"), seed=0)
    env.reset(seed=0)
    env.physics.timeout = 3.0
    env.step({a: 0 for a in env.agents})
    assert len(env.debug_images) == 1 and "timeout" in env.debug_images[0]
    assert os.path.getsize(env.debug_images[0]) > 1000


def test_render_cli_writes_a_decodable_mp4(tmp_path):
    out = tmp_path / "episode.mp4"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "qmarl",
            "render",
            "--scheme",
            "comp4",
            "--rounds",
            "2",
            "--width",
            "160",
            "--height",
            "128",
            "--out",
            str(out),
            "--frames",
            str(tmp_path / "png"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    import imageio.v2 as imageio

    with imageio.get_reader(out) as reader:
        decoded = sum(1 for _ in reader)
    pngs = len(list((tmp_path / "png").glob("*.png")))
    assert decoded == pngs > 2
    assert f"{pngs} frames" in r.stdout
    # the default time-lapse: 30 simulated seconds per second of video at 20 fps, a frame
    # every 1.5 simulated s (plus the first frame of the episode and of each round)
    simulated = float(re.search(r"of (\d+) s simulated, 30x", r.stdout).group(1))
    assert abs(pngs - (simulated / 1.5 + 3)) <= 3, (pngs, simulated)


def test_render_cli_default_is_a_time_lapse():
    from qmarl.cli.render import DEFAULT_SPEED, register_defaults

    args = register_defaults()
    assert args.speed is None and args.sim_fps is None and args.fps == 20
    # a 30-round episode simulates about 2,300 s (docs/benchmarks.md): at most 2 min of video
    assert 2300 / DEFAULT_SPEED <= 120 and 3000 / DEFAULT_SPEED <= 120


@pytest.mark.parametrize("name", ["lcd_factory", "lcd_factory_xl"])
def test_scenario_show_writes_a_png(tmp_path, name):
    out = tmp_path / f"{name}.png"
    r = subprocess.run(
        [sys.executable, "-m", "qmarl", "scenario", "show", name, "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    from PIL import Image

    img = np.asarray(Image.open(out))
    assert img.shape[0] > 300 and img.shape[1] > 600 and img.std() > 20
