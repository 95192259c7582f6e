"""Run one random-policy episode of a scenario through the PettingZoo API and print Table IV.

python scripts/examples/random_episode.py [--scenario lcd_factory] [--drive planar|wheels] [--seed 0]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import factory3d
from qmarl.metrics import REPORT_LABELS

LABELS = REPORT_LABELS | {"robot_contacts": "physics: robot-robot contacts"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="lcd_factory")
    ap.add_argument("--drive", default="planar", choices=["planar", "wheels"])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    env = factory3d.make_env(args.scenario, drive=args.drive, seed=args.seed)
    obs, _ = env.reset(seed=args.seed)
    rng = np.random.default_rng(args.seed)
    start = time.perf_counter()
    sim = 0.0
    while env.agents:
        actions = {a: int(rng.integers(env.n_actions)) for a in env.agents}
        obs, rewards, terms, truncs, infos = env.step(actions)
        sim += infos[env.possible_agents[0]]["factory"]["sim_time"]
    wall = time.perf_counter() - start
    episode = infos[env.possible_agents[0]]["factory"]["episode"]
    print(
        f"random policy, {args.scenario}, {args.drive} drive, {env.horizon} rounds, seed {args.seed}"
    )
    for key, label in LABELS.items():
        print(f"  {label:42s} {episode[key]:10.1f}")
    print(
        f"  {env.horizon / wall:.2f} rounds/s, {sim / wall:.0f}x real time ({sim:.0f} s simulated in {wall:.1f} s)"
    )


if __name__ == "__main__":
    main()
