"""Frames per second of offscreen rendering at 640x480, per camera, fast and high quality;
and the share of a video episode's wall time spent rendering versus simulating.

    python scripts/bench_render.py [--frames 40] [--rounds 2]
"""

from __future__ import annotations

import argparse
import statistics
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    env = factory3d.make_env("lcd_factory", render_mode="rgb_array", seed=0)
    env.reset(seed=0)
    env.step({a: 3 for a in env.agents})  # robots spread over the floor
    print(f"backend {factory3d.gl_backend()}, 640x480, median of {args.frames} frames")
    print("| camera | fast [fps] | high [fps] | ratio |")
    print("|---|---|---|---|")
    for cam in ["overview", "top", "follow:0", "dock:W1"]:
        f, h = fps(env, cam, "fast", args.frames), fps(env, cam, "high", max(5, args.frames // 4))
        print(f"| {cam} | {f:.1f} | {h:.1f} | {f / h:.1f}x |", flush=True)
    # a video episode: physics with frames at 10 fps of simulated time
    env = factory3d.make_env(
        "lcd_factory", render_mode="rgb_array", seed=0, episode_rounds=args.rounds
    )
    env.reset(seed=0)
    renderer = env._get_renderer()
    render_time, count = [0.0], [0]
    original = renderer.frame

    def timed(*a, **k):
        t0 = time.perf_counter()
        out = original(*a, **k)
        render_time[0] += time.perf_counter() - t0
        count[0] += 1
        return out

    renderer.frame = timed
    t0 = time.perf_counter()
    while env.agents:
        env.step({a: 5 for a in env.agents})
    wall = time.perf_counter() - t0
    share = render_time[0] / wall
    print(
        f"\nvideo episode of {args.rounds} rounds: {count[0]} frames in {wall:.1f} s; rendering {100 * share:.0f} %, "
        f"simulating and control {100 * (1 - share):.0f} %; {wall / args.rounds:.1f} s per round"
    )
    print(
        f"projected wall time of a 30-round video at 10 fps of sim time: {30 * wall / args.rounds / 60:.1f} min"
    )


if __name__ == "__main__":
    main()
