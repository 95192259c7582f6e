"""What the factory shows its learner: each AMR's observation, the state, and the infos.

Observation ``z^n`` of AMR n (all in [0, 1], one RY-encoded qubit each): its index in binary
(``ceil(log2 N)`` bits), its load / c^A_max, every warehouse's load / c^W_max, the precision of
its load, and the episode's progress t / T. State ``s`` (for the centralised critic): every
AMR's load / c^A_max and last delay (``-u^d / DELAY_SCALE``, clipped to 1), every warehouse's
load / c^W_max, the mean precision of the AMRs' loads, and t / T. The infos of a round carry
the paper's Table IV metrics (``factory3d.env.factory_env.TABLE4``), the physics facts, each AMR's share
of the reward (``reward_share``) and its weighted terms (``reward_terms``, keys
``factory3d.env.logistics.REWARD_TERMS``), and, after the last round, the episode's totals and means.
"""

from __future__ import annotations

import numpy as np

from factory3d.env.logistics import REWARD_TERMS

__all__ = [
    "DELAY_SCALE",
    "episode_summary",
    "index_bits",
    "observations",
    "paper_state",
    "round_infos",
    "state",
]

DELAY_SCALE = 8.0  # -u^d of 8 (e.g. a 5x trip with QC) maps to 1 in the state
# Table IV metrics reported per episode as means over its rounds (the others are totals)
_EPISODE_MEANS = ("amr_load", "warehouse_load", "precision")


def index_bits(n: int, bits: int) -> np.ndarray:
    """(n, bits) float32: agent k's index in binary, most significant bit first."""
    return np.array(
        [[(k >> (bits - 1 - b)) & 1 for b in range(bits)] for k in range(n)], dtype=np.float32
    )


def observations(
    agents: list[str],
    bits: np.ndarray,
    amr_fill: np.ndarray,
    warehouse_fill: np.ndarray,
    precision: np.ndarray,
    progress: float,
    paper: bool = False,
) -> dict[str, np.ndarray]:
    """Every agent's ``z^n`` (float32): index bits, own load / c^A_max, warehouse loads /
    c^W_max, own load's precision, t / T; ``paper``: the first three only, the paper's
    ``z^n = {n_2, c^{A,n}} u {c^{W,m}}`` (Table II: 6 entries for N = 6, M = 2)."""
    n = len(agents)
    cols = [
        bits,
        np.asarray(amr_fill, np.float32)[:, None],
        np.broadcast_to(np.asarray(warehouse_fill, np.float32), (n, len(warehouse_fill))),
    ]
    if not paper:
        cols += [np.asarray(precision, np.float32)[:, None], np.full((n, 1), progress, np.float32)]
    return dict(zip(agents, np.concatenate(cols, axis=1), strict=True))


def state(
    amr_fill: np.ndarray,
    last_delay: np.ndarray,
    warehouse_fill: np.ndarray,
    mean_precision: float,
    progress: float,
) -> np.ndarray:
    """The critic's ``s`` (float32): AMR loads, last delays ``min(-u^d / DELAY_SCALE, 1)``,
    warehouse loads, mean precision, t / T."""
    delay = np.minimum(-last_delay / DELAY_SCALE, 1.0)
    return np.concatenate([amr_fill, delay, warehouse_fill, [mean_precision, progress]]).astype(
        np.float32
    )


def paper_state(amr_fill: np.ndarray, warehouse_fill: np.ndarray) -> np.ndarray:
    """Table II's 8-entry state (N = 6, M = 2): AMR loads / c^A_max, warehouse loads / c^W_max.
    (The text's ``s_t`` also lists the delays ``u^d``, which would make it 14.)"""
    return np.concatenate([amr_fill, warehouse_fill]).astype(np.float32)


def episode_summary(totals: dict, horizon: int, reward_total: float) -> dict:
    """The last round's ``infos["factory"]["episode"]``: Table IV loads and precision as means
        over the ``horizon`` rounds, the rest as totals; the total reward. (How a round was computed --
    simulated or looked up in the physics cache -- is never part of it: the same seed gives the
    same infos with the cache cold, warm or off.)"""
    ep = dict(totals)
    for k in _EPISODE_MEANS:
        ep[k] /= horizon
    ep["total_reward"] = reward_total
    return ep


def round_infos(
    agents: list[str],
    metrics: dict,
    result,
    per_agent: dict,
    warehouses: list[str],
    round_index: int,
    episode: dict | None,
) -> dict[str, dict]:
    """Per agent: its own facts of the round (load, precision, errand, utilities, reward share,
    travel) and, shared by all, ``"factory"``: the round's ``metrics``, its physics facts from
    ``result`` (a ``RoundResult``) and, after the last round, ``episode``."""
    factory = dict(metrics) | {
        "round": round_index,
        "sim_time": float(result.sim_time),
        "timed_out": bool(result.timed_out.any()),
        "timeout_cause": result.timeout_cause,
        "robot_contacts": int(result.robot_contacts.sum() // 2),
        "obstacle_contacts": int(result.obstacle_contacts.sum()),
    }
    if episode is not None:
        factory["episode"] = episode
    pa = {k: v.tolist() for k, v in per_agent.items()}  # one conversion per array, not per entry
    precision = (100 * per_agent["precision"]).tolist()
    travel, dist, wait = (
        a.tolist() for a in (result.travel_time, result.distance, result.wait_time)
    )
    robots, obstacles = result.robot_contacts.tolist(), result.obstacle_contacts.tolist()
    timed_out = result.timed_out.tolist()
    return {
        agent: {
            "load": pa["load"][k],
            "precision": precision[k],
            "delivered": pa["delivered"][k],
            "amr_overflow": pa["overflow"][k],
            "amr_underflow": pa["underflow"][k],
            "destination": warehouses[pa["destination"][k]],
            "quantity": pa["quantity"][k],
            "qc": pa["qc"][k],
            "u_q": pa["u_q"][k],
            "u_d": pa["u_d"][k],
            "u_b": pa["u_b"][k],
            "reward_share": pa["reward_share"][k],
            "reward_terms": dict(zip(REWARD_TERMS, pa["reward_terms"][k], strict=True)),
            "travel_time": travel[k],
            "distance": dist[k],
            "wait_time": wait[k],
            "robot_contacts": robots[k],
            "obstacle_contacts": obstacles[k],
            "timed_out": timed_out[k],
            "factory": factory,
        }
        for k, agent in enumerate(agents)
    }
