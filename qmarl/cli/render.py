"""``qmarl render``: play greedy episodes with physics and write an H.264 video (and PNGs).

The default is a time-lapse: ``--speed 30`` simulated seconds per second of video, so a whole
30-round episode (about 2,300 s of factory time) is about 77 s of video; ``--speed 1`` (or
``--sim-fps``) plays it slower, down to real time.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from qmarl.cli.common import env_factory
from qmarl.config import TrainConfig
from qmarl.errors import QmarlError
from qmarl.io import fsync_dir, write_errors

DEFAULT_SPEED = 30.0  # an episode (~2,300 simulated s) becomes ~77 s of video


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("render", help="render episodes of a trained run or a scheme to an mp4")
    p.add_argument("run_dir", nargs="?", help="run directory written by qmarl train")
    p.add_argument("--scheme", help="render an untrained scheme (comp4: the random walk) instead")
    p.add_argument("--scenario", help="floor plan (default: the run's, or lcd_factory)")
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument(
        "--rounds", type=int, default=None, help="rounds per episode (default: the scenario's)"
    )
    p.add_argument("--camera", default="overview", help="overview | top | follow:N | dock:NAME")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--fps", type=int, default=20, help="frames per second of the video")
    p.add_argument(
        "--speed",
        type=float,
        default=None,
        help=f"simulated seconds per second of video (default {DEFAULT_SPEED:g}: a time-lapse, "
        "one 30-round episode in about 1.5 min of video); 1 is real time",
    )
    p.add_argument(
        "--sim-fps",
        type=float,
        default=None,
        help="frames per simulated second instead of --speed (speed = fps / sim-fps)",
    )
    p.add_argument("--quality", choices=["fast", "high"], default="fast")
    p.add_argument("--drive", choices=["planar", "wheels", "abstract"], default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="the .mp4 file to write")
    p.add_argument("--frames", default=None, help="also write every frame as PNG into this folder")
    p.set_defaults(run=run)


def register_defaults(**values) -> argparse.Namespace:
    """The render command's arguments with their defaults, overridden by ``values``."""
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    register(sub)
    ns = parser.parse_args(["render", "--out", values.get("out", "out.mp4")])
    for k, v in values.items():
        setattr(ns, k, v)
    return ns


def run(args: argparse.Namespace) -> int:
    speed = _speed(args)
    env, policy = _env_and_policy(args, speed)
    renderer = env.make_renderer(args.width, args.height, args.camera, args.quality)
    env.set_renderer(renderer)
    video = _Video(Path(args.out), args.fps, args.frames)
    renderer.sink = video.append
    t0 = time.perf_counter()
    try:
        simulated = _play(env, renderer, policy, args.episodes, args.seed, video.append)
        video.finish()
    except BaseException:
        video.abort()
        raise
    finally:
        env.close()
    what = (
        f"{args.episodes * env.horizon} rounds of the abstract factory"
        if env.abstract
        else f"{simulated:.0f} s simulated, {speed:g}x"
    )
    print(
        f"wrote {video.out}: {video.count} frames at {args.fps} fps ({video.count / args.fps:.1f} s "
        f"of video of {what}) in {time.perf_counter() - t0:.1f} s"
    )
    return 0


def _speed(args: argparse.Namespace) -> float:
    """Simulated seconds per second of video, after checking the arguments."""
    if bool(args.run_dir) == bool(args.scheme):
        raise QmarlError("give a run directory or --scheme NAME (exactly one)")
    if not args.out.endswith(".mp4"):
        raise QmarlError(f"--out must be an .mp4 file, got {args.out!r}")
    for key in ("episodes", "fps"):
        if getattr(args, key) < 1:
            raise QmarlError(f"--{key} must be >= 1, got {getattr(args, key)}")
    if args.speed is not None and args.sim_fps is not None:
        raise QmarlError("give --speed or --sim-fps, not both")
    for key in ("speed", "sim_fps"):
        value = getattr(args, key)
        if value is not None and not value > 0:
            raise QmarlError(f"--{key.replace('_', '-')} must be > 0, got {value}")
    return args.fps / args.sim_fps if args.sim_fps else (args.speed or DEFAULT_SPEED)


def _env_and_policy(args: argparse.Namespace, speed: float):
    """The rendering environment (the run's, with the command line's overrides) and the policy
    (the run's trained actor, or an untrained ``--scheme``)."""
    # torch and NumPy load when the command runs, not for qmarl --help (and after configure_torch)
    from qmarl.learn.trainer import build_models
    from qmarl.run.envpool import env_sizes
    from qmarl.run.evaluate import load_policy
    from qmarl.run.rollout import Policy

    if args.run_dir:
        cfg, actor = load_policy(args.run_dir)
    else:
        cfg = TrainConfig(scheme=args.scheme).validate("command line")
        actor = None
    for key, value in (
        ("scenario", args.scenario),
        ("drive", args.drive),
        ("episode_rounds", args.rounds),
    ):
        if value:
            cfg.env = cfg.env | {key: value}
    env = env_factory(cfg, render_mode="rgb_array", frame_interval=speed / args.fps)()
    if actor is None:
        actor, _, _ = build_models(cfg, env_sizes(env))
    env.scheme_name = cfg.scheme
    return env, Policy(actor)


def _play(env, renderer, policy, episodes: int, seed: int, sink) -> float:
    """Greedy episodes (seeds ``seed``, ``seed + 1``, ...): a frame after each reset, the
    renderer's frames during each round; returns the simulated seconds."""
    from tqdm import tqdm

    # torch and NumPy load when the command runs, not for qmarl --help (and after configure_torch)
    from qmarl.run.envpool import EnvPool
    from qmarl.run.rollout import Round, rollout

    simulated = 0.0
    pool = EnvPool(lambda: env, 1, 0)  # the one environment, in this process
    with tqdm(total=episodes * env.horizon, unit="round", desc="render", dynamic_ncols=True) as bar:

        def finish(r: Round) -> None:
            nonlocal simulated
            round_time = r.infos[0]["factory"]["sim_time"]
            renderer.finish_round(round_time)
            simulated += round_time
            bar.update(1)

        for e in range(episodes):
            rollout(
                pool,
                policy,
                [seed + e],
                greedy=True,
                on_reset=lambda obs: sink(renderer.frame(env)),
                on_round=finish,
            )
    return simulated


class _Video:
    """An H.264 file written under a temporary name and renamed when complete (``abort``
    removes it), and optionally every frame as a PNG."""

    def __init__(self, out: Path, fps: int, frames: str | None):
        import imageio.v2 as imageio

        self.out, self.count = out, 0
        out.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = out.with_name(f".{out.name}.tmp.mp4")
        self.frames_dir = Path(frames) if frames else None
        if self.frames_dir:
            self.frames_dir.mkdir(parents=True, exist_ok=True)
        self.writer = imageio.get_writer(
            self.tmp, fps=fps, codec="libx264", quality=7, macro_block_size=8, pixelformat="yuv420p"
        )

    def append(self, img) -> None:
        from PIL import Image

        self.writer.append_data(img)
        if self.frames_dir:
            Image.fromarray(img).save(self.frames_dir / f"frame{self.count:06d}.png")
        self.count += 1

    def finish(self) -> None:
        with write_errors(self.out):
            self.writer.close()
            os.replace(self.tmp, self.out)
            fsync_dir(self.out.parent)

    def abort(self) -> None:
        self.writer.close()
        self.tmp.unlink(missing_ok=True)
