"""Rendering speed: frames per second at 640x480 per camera (fast and high quality), and one
whole 30-round episode rendered by ``qmarl render`` with its default time-lapse, beside the
old default (10 frames per simulated second) measured on a few rounds of the same run.

    python scripts/bench/bench_render.py [--frames 40] [--rounds 30] [--baseline-rounds 2]
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time

import factory3d


def fps(env, camera: str, quality: str, frames: int) -> float:
    r = factory3d.FactoryRenderer(env, 640, 480, camera, quality)
    r.frame(env)
    times = []
    for _ in range(frames):
        t0 = time.perf_counter()
        r.frame(env)
        times.append(time.perf_counter() - t0)
    r.close()
    return 1.0 / statistics.median(times)


def render_video(out: str, rounds: int, *extra: str) -> dict:
    """``qmarl render --scheme comp4`` into ``out``: wall time, frames, simulated and video s."""
    t0 = time.perf_counter()
    r = subprocess.run(
        [sys.executable, "-m", "qmarl", "render", "--scheme", "comp4", "--rounds", str(rounds)]
        + ["--out", out, *extra],
        capture_output=True,
        text=True,
        check=True,
    )
    wall = time.perf_counter() - t0
    import imageio.v2 as imageio

    with imageio.get_reader(out) as reader:
        meta = reader.get_meta_data()
        frames = sum(1 for _ in reader)
    simulated = float(re.search(r"of (\d+) s simulated", r.stdout).group(1))
    loop = float(re.search(r"\) in ([\d.]+) s", r.stdout).group(1))  # without start-up
    return {
        "loop_s": loop,
        "rounds": rounds,
        "frames": frames,
        "video_s": frames / meta["fps"],
        "simulated_s": simulated,
        "wall_s": wall,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--rounds", type=int, default=30, help="rounds of the time-lapse episode")
    ap.add_argument("--baseline-rounds", type=int, default=2)
    args = ap.parse_args()
    env = factory3d.make_env("lcd_factory", render_mode="rgb_array", seed=0)
    env.reset(seed=0)
    env.step({a: 3 for a in env.agents})  # robots spread over the floor
    print(
        f"backend {factory3d.gl_backend()}, 640x480 (3-D view 448x480 + panel), load {os.getloadavg()[0]:.1f}"
    )
    print(f"median of {args.frames} frames")
    print("| camera | fast [fps] | high [fps] | ratio |")
    print("|---|---|---|---|")
    for cam in ["overview", "top", "follow:0", "dock:W1"]:
        f, h = fps(env, cam, "fast", args.frames), fps(env, cam, "high", max(5, args.frames // 4))
        print(f"| {cam} | {f:.1f} | {h:.1f} | {f / h:.1f}x |", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        new = render_video(os.path.join(tmp, "new.mp4"), args.rounds)
        old = render_video(os.path.join(tmp, "old.mp4"), args.baseline_rounds, "--sim-fps", "10")
    scale = args.rounds / old["rounds"]
    print(f"\n`qmarl render --scheme comp4`, 20 fps video, load {os.getloadavg()[0]:.1f}")
    print("| setting | rounds | simulated [s] | frames | video [s] | render loop [s] | wall [s] |")
    print("|---|---|---|---|---|---|---|")
    print(
        f"| default time-lapse (--speed 30) | {new['rounds']} | {new['simulated_s']:.0f} | "
        f"{new['frames']} | {new['video_s']:.1f} | {new['loop_s']:.1f} | {new['wall_s']:.1f} |"
    )
    print(
        f"| old default (--sim-fps 10), measured | {old['rounds']} | {old['simulated_s']:.0f} | "
        f"{old['frames']} | {old['video_s']:.1f} | {old['loop_s']:.1f} | {old['wall_s']:.1f} |"
    )
    print(
        f"| old default, projected to {args.rounds} rounds | {args.rounds} | "
        f"{old['simulated_s'] * scale:.0f} | {old['frames'] * scale:.0f} | "
        f"{old['video_s'] * scale:.0f} | {old['loop_s'] * scale:.0f} | - |"
    )
    print(
        f"\nwhole episode: {new['video_s']:.0f} s of video in {new['wall_s']:.0f} s of wall time; "
        f"the old default would take {old['loop_s'] * scale / new['loop_s']:.1f}x the render time "
        f"for {old['video_s'] * scale / new['video_s']:.1f}x the video length"
    )


if __name__ == "__main__":
    main()
