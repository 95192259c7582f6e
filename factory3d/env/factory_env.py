"""The paper's smart-factory POMDP (§IV-B) as a PettingZoo ``ParallelEnv`` driven by physics.

One ``step`` is one decision round: every AMR's action is decoded into (destination
warehouse ``i``, conveyed quantity level ``p``, quality-control request ``q``), turned into an
errand (bay -> [QC bay -> defect point] -> warehouse dock -> bay), driven in MuJoCo, and the
measured trips feed the logistics model of :mod:`factory3d.env.logistics`. What the learner sees
(observations, state, infos) is built by :mod:`factory3d.env.observation`.

With ``drive = "abstract"`` the same env is the paper's own factory: no floor plan geometry,
no MuJoCo (not even imported), a round is one time step and the delay utility exactly eq. 3
(:mod:`factory3d.rounds.abstract`).
"""

from __future__ import annotations

import logging
import math
from dataclasses import fields
from pathlib import Path

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from factory3d.env import logistics as L
from factory3d.env import observation as O
from factory3d.env.codec import ActionCodec
from factory3d.env.config import FactoryConfig
from factory3d.env.lookahead import LookaheadMixin
from factory3d.env.observation import DELAY_SCALE
from factory3d.env.viewing import ViewingMixin
from factory3d.errors import ActionError, PhysicsError, ScenarioError
from factory3d.fleet.errand import RoundResult
from factory3d.floorplan.numbers import FactoryNumbers
from factory3d.floorplan.scenario import BUILTIN, Scenario
from factory3d.rounds.abstract import AbstractRounds

__all__ = ["DELAY_SCALE", "TABLE4", "FactoryConfig", "FactoryEnv", "make_env"]

log = logging.getLogger("factory3d")

# the paper's Table IV metrics in the per-round and episode infos; qmarl.metrics.TABLE4_KEYS is
# the learner's copy (the packages never import each other): tests/test_boundaries.py checks both
TABLE4 = (
    "amr_load",
    "warehouse_load",
    "amr_overflow",
    "warehouse_overflow",
    "amr_underflow",
    "warehouse_underflow",
    "precision",
    "processing_time",
)


def make_env(scenario: str = "lcd_factory", **overrides) -> FactoryEnv:
    """A factory environment for a built-in floor plan name or an MJCF path.

    ``overrides`` are :class:`FactoryConfig` fields (``n_amrs``, ``drive``, ``seed``, ...).
    """
    names = {f.name for f in fields(FactoryConfig)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ScenarioError(
            f"unknown environment option {unknown[0]!r}; known: {', '.join(sorted(names))}"
        )
    return FactoryEnv(FactoryConfig(scenario=str(scenario), **overrides))


class FactoryEnv(LookaheadMixin, ViewingMixin, ParallelEnv):
    """N AMR agents, one shared reward, physics rounds. See the module docstring; the action
    codec, the planner's look-ahead and the rendering hooks live in :mod:`factory3d.env.codec`,
    :mod:`factory3d.env.lookahead` and :mod:`factory3d.env.viewing`."""

    metadata = {
        "render_modes": ["rgb_array"],
        "name": "factory3d_lcd_v0",
        "is_parallelizable": True,
    }

    def __init__(self, config: FactoryConfig | None = None):
        self.config = cfg = config or FactoryConfig()
        cfg.validate()
        self.abstract = cfg.drive == "abstract"
        path = cfg.scenario if cfg.scenario not in BUILTIN else None
        if self.abstract:  # the paper's own factory: the plan's numbers, no geometry or MuJoCo
            self.scenario = FactoryNumbers.load(cfg.scenario, cfg.n_amrs)
        elif path:
            self.scenario = Scenario.from_mjcf(Path(path), n_amrs=cfg.n_amrs)
        else:
            self.scenario = Scenario.builtin(cfg.scenario, n_amrs=cfg.n_amrs)
        sc = self.scenario
        self.n, self.m = sc.n_amrs, sc.n_warehouses
        self.horizon = cfg.episode_rounds or int(sc.constants["episode_rounds"])
        self.levels = np.linspace(cfg.p_min, cfg.p_max, cfg.quantity_levels)
        self.codec = ActionCodec(self.m, self.levels)
        self.n_actions = self.codec.n_actions
        self.bits = max(1, math.ceil(math.log2(self.n)))
        self.possible_agents = [f"amr_{k}" for k in range(self.n)]
        self.agents: list[str] = []
        self.render_mode = cfg.render_mode
        # the round model: MuJoCo rounds through their cache, or the paper's one time step
        self.physics = AbstractRounds(self.n) if self.abstract else self._physics_runner(cfg)
        self.tau_ref = self.physics.tau_ref()
        paper = cfg.observation == "paper"  # Table II's sizes: z = (bits, c^A, c^W), s = (c^A, c^W)
        obs_dim = self.bits + 1 + self.m + (0 if paper else 2)
        state_dim = self.n + self.m if paper else 2 * self.n + self.m + 2
        self._obs_space = spaces.Box(0.0, 1.0, shape=(obs_dim,), dtype=np.float32)
        self._act_space = spaces.Discrete(self.n_actions)
        self.state_space = spaces.Box(0.0, 1.0, shape=(state_dim,), dtype=np.float32)
        self._index_bits = O.index_bits(self.n, self.bits)
        self.c_amr_max = float(sc.constants["amr_capacity"])
        self.c_wh_max = np.array([w.capacity for w in sc.warehouses])
        self.schedule = L.PrecisionSchedule([(0, tuple(cfg.precisions))])
        self.rng = np.random.default_rng(cfg.seed)
        self._renderer = None
        self.scheme_name = ""  # shown on rendered frames
        self.current_errand = None  # (destinations, qc) of the round being driven
        self.debug_images: list[str] = []
        if cfg.debug_dir:
            self.physics.event_callback = self._physics_event
            self.physics.replay_events = cfg.debug_replay
        self._init_state()

    def _physics_runner(self, cfg: FactoryConfig):
        """The MuJoCo rounds of the floor plan, through the physics cache (imported here, so
        that the abstract factory never loads MuJoCo)."""
        from factory3d.rounds.cache import RoundCache
        from factory3d.rounds.physics import PhysicsRunner

        physics = PhysicsRunner(
            self.scenario,
            drive=cfg.drive,
            frame_interval=cfg.frame_interval if cfg.render_mode else None,
        )
        physics.cache = RoundCache.open(cfg.physics_cache, physics.digest, self.n)
        return physics

    # -- PettingZoo API ----------------------------------------------------------------------
    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Discrete:
        return self._act_space

    def reset(self, seed: int | None = None, options: dict | None = None):
        """Start an episode. ``options``: ``{"precision_schedule": PrecisionSchedule}``."""
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        options = options or {}
        self.schedule = options.get("precision_schedule") or L.PrecisionSchedule(
            [(0, tuple(self.config.precisions))]
        )
        self.physics.reset()
        self._init_state()
        self.agents = list(self.possible_agents)
        return self._observations(), {a: {} for a in self.agents}

    def step(self, actions: dict):
        if not self.agents:
            raise ActionError("step() called on a finished episode; call reset() first")
        decoded = self.codec.check(actions, self.agents, self.possible_agents)  # before any change
        dest, level, qc = decoded.T
        self.current_errand = (dest, qc)
        try:
            if self.abstract:
                result = self.physics.run_round(self.n)
            else:
                result = self.physics.run_round(self.joint_errands(dest, qc), self._frame_callback)
        except PhysicsError as exc:
            path = self._debug_image("fault", list(range(self.n)))
            raise PhysicsError(f"{exc}; debug image {path}" if path else str(exc)) from None
        metrics, rewards_value = self._apply_round(dest, level, qc, result)
        self.t += 1
        self._reward_total += rewards_value
        done = self.t >= self.horizon
        obs = self._observations()
        infos = self._infos(metrics, result, done)
        agents = list(self.agents)
        if done:
            self.agents = []
        rewards = {a: rewards_value for a in agents}
        terminations = {a: False for a in agents}
        truncations = {a: done for a in agents}
        return obs, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """The centralised critic's state ``s`` (see :mod:`factory3d.env.observation`)."""
        if self.config.observation == "paper":
            return O.paper_state(self.c_amr / self.c_amr_max, self.c_wh / self.c_wh_max)
        return O.state(
            self.c_amr / self.c_amr_max,
            self.last_delay,
            self.c_wh / self.c_wh_max,
            self.p_amr.mean(),
            self.t / self.horizon,
        )

    def close(self) -> None:
        p = self.physics
        if p.rounds_simulated + p.rounds_cached:  # how, not what: a log line, never infos
            log.info(
                "physics: %d round(s) simulated, %d from the cache",
                p.rounds_simulated,
                p.rounds_cached,
            )
        if self.physics.cache is not None:
            self.physics.cache.close()
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # -- actions (factory3d.env.codec) ------------------------------------------------------
    def decode_action(self, action: int) -> tuple[int, float, int]:
        """Action index -> (warehouse index i, quantity in kg, QC request q).

        ``action = (i * |P| + p) * 2 + q`` with ``i < M``, ``p < |P|``, ``q in {0, 1}``.
        """
        return self.codec.decode(action)

    def encode_action(self, warehouse: int, level: int, qc: int) -> int:
        return self.codec.encode(warehouse, level, qc)

    # -- the paper's model --------------------------------------------------------------------
    def _init_state(self) -> None:
        self.t = 0
        self.c_amr = self.rng.uniform(0.0, 0.5, self.n) * self.c_amr_max
        self.p_amr = self.schedule.draw_initial(self.rng, self.n)
        self.c_wh = self.rng.uniform(0.25, 0.75, self.m) * self.c_wh_max
        self.last_delay = np.full(self.n, -1.0)
        self._reward_total = 0.0
        self._episode = {k: 0.0 for k in TABLE4} | {
            "timeouts": 0,
            "robot_contacts": 0,
            "obstacle_contacts": 0,
        }
        self._round_reward = 0.0

    def _apply_round(self, dest, level, qc, result: RoundResult):
        c = self.scenario.constants
        requested = self.levels[level]
        load, prec, defects = L.quality_control(self.c_amr, self.p_amr, qc)
        delivered = np.minimum(requested, load)
        amr_under = requested - delivered  # asked to convey more than was on board
        inflow = np.bincount(dest, weights=delivered, minlength=self.m)
        outflow = L.warehouse_outflow(self.rng, self.m, c["outflow_mean"], c["outflow_std"])
        self.c_wh, wh_over, wh_under = L.clip_load(self.c_wh, outflow, inflow, self.c_wh_max)
        intake = L.amr_intake(self.rng, self.n, c["w_load"], c["b_max"])
        p_new = self.schedule.draw(self.rng, self.t, self.n)
        remaining = load - delivered
        self.c_amr, amr_over, _ = L.clip_load(remaining, 0.0, intake, self.c_amr_max)
        kept = intake - amr_over
        self.p_amr = L.mix_precision(remaining, prec, kept, p_new)
        cfg = self.config
        u_q = L.precision_utility(prec, shifted=cfg.precision_utility == "shifted")
        u_d = L.delay_utility(result.travel_time, self.tau_ref, qc, c["tau_qual"])
        per_kg = cfg.balance_units == "kg"
        u_b = L.amr_balance_utility(amr_over, amr_under, 1.0 if per_kg else self.c_amr_max)
        u_w = L.warehouse_balance_utility(wh_over, wh_under, 1.0 if per_kg else self.c_wh_max)
        r = L.reward(u_q, u_d, u_b, u_w, cfg.w_d, cfg.w_b, cfg.w_W)
        self.last_delay = u_d
        metrics = {
            "amr_load": float(self.c_amr.mean()),
            "warehouse_load": float(self.c_wh.mean()),
            "amr_overflow": float(amr_over.sum()),
            "warehouse_overflow": float(wh_over.sum()),
            "amr_underflow": float(amr_under.sum()),
            "warehouse_underflow": float(wh_under.sum()),
            "precision": float(100.0 * prec.mean()),
            "processing_time": float(-u_d.sum() * c["round_minutes"]),
            "reward": r,
            "qc_requests": int(qc.sum()),
            "defects_removed": float(defects.sum()),
        }
        self._per_agent = {
            "load": self.c_amr.copy(),
            "precision": prec,
            "delivered": delivered,
            "overflow": amr_over,
            "underflow": amr_under,
            "u_q": u_q,
            "u_d": u_d,
            "u_b": u_b,
            "reward_share": L.agent_rewards(u_q, u_d, u_b, u_w, cfg.w_d, cfg.w_b, cfg.w_W),
            "reward_terms": L.agent_reward_terms(u_q, u_d, u_b, u_w, cfg.w_d, cfg.w_b, cfg.w_W),
            "destination": dest,
            "quantity": requested,
            "qc": qc,
        }
        for k in TABLE4:
            self._episode[k] += metrics[k]
        self._episode["timeouts"] += int(result.timed_out.any())
        self._episode["robot_contacts"] += int(result.robot_contacts.sum() // 2)
        self._episode["obstacle_contacts"] += int(result.obstacle_contacts.sum())
        self._round_reward = r
        return metrics, r

    def _observations(self) -> dict:
        return O.observations(
            self.possible_agents,
            self._index_bits,
            self.c_amr / self.c_amr_max,
            self.c_wh / self.c_wh_max,
            self.p_amr,
            self.t / self.horizon,
            paper=self.config.observation == "paper",
        )

    def _infos(self, metrics: dict, result: RoundResult, done: bool) -> dict:
        episode = (
            O.episode_summary(self._episode, self.horizon, self._reward_total) if done else None
        )
        return O.round_infos(
            self.possible_agents,
            metrics,
            result,
            self._per_agent,
            [w.name for w in self.scenario.warehouses],
            self.t,
            episode,
        )
