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
from factory3d.env.config import FactoryConfig
from factory3d.env.observation import DELAY_SCALE
from factory3d.errors import ActionError, FactoryError, PhysicsError, ScenarioError
from factory3d.fleet.errand import Errand, RoundResult, Stop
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


class FactoryEnv(ParallelEnv):
    """N AMR agents, one shared reward, physics rounds. See the module docstring."""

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
        self.n_actions = self.m * cfg.quantity_levels * 2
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
        decoded = self._check_actions(actions)  # raises before anything changes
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

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return self._get_renderer().frame(self)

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

    # -- look-ahead (planners) ----------------------------------------------------------------
    def snapshot(self) -> dict:
        """Everything a round changes, as copies. ``restore(snapshot)`` puts the episode back
        exactly (the same next draws, the same bits), so a planner can try actions with
        ``step`` and undo them. A round's physics is a pure function of its errands (every
        round starts docked), so nothing of the rounds' model is in it."""
        return {
            "t": self.t,
            "agents": list(self.agents),
            "c_amr": self.c_amr.copy(),
            "p_amr": self.p_amr.copy(),
            "c_wh": self.c_wh.copy(),
            "last_delay": self.last_delay.copy(),
            "reward_total": self._reward_total,
            "round_reward": self._round_reward,
            "episode": dict(self._episode),
            "per_agent": getattr(self, "_per_agent", None),
            "current_errand": self.current_errand,
            "rng": self.rng.bit_generator.state,
        }

    def restore(self, snapshot: dict, seed: int | None = None) -> None:
        """Return to ``snapshot``. With ``seed`` the draws from here on (outflow, intake,
        precision) come from a generator seeded with it instead: a sampled future, not the
        episode's own, which is what a planner that does not see the future may use."""
        self.t = snapshot["t"]
        self.agents = list(snapshot["agents"])
        self.c_amr = snapshot["c_amr"].copy()
        self.p_amr = snapshot["p_amr"].copy()
        self.c_wh = snapshot["c_wh"].copy()
        self.last_delay = snapshot["last_delay"].copy()
        self._reward_total = snapshot["reward_total"]
        self._round_reward = snapshot["round_reward"]
        self._episode = dict(snapshot["episode"])
        self._per_agent = snapshot["per_agent"]
        self.current_errand = snapshot["current_errand"]
        if seed is None:
            self.rng.bit_generator.state = snapshot["rng"]
        else:
            self.rng = np.random.default_rng(seed)

    # -- joint errands (what the physics cache is keyed by) --------------------------------------
    @property
    def n_joint_errands(self) -> int:
        """``(2 M)^N``: every AMR's (destination warehouse, QC request), jointly."""
        return (2 * self.m) ** self.n

    def joint_errand(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """``(destinations, qc)`` of joint errand ``index``: base-2M digits, AMR 0 first,
        each digit ``i * 2 + q``."""
        if not 0 <= index < self.n_joint_errands:
            raise ActionError(f"joint errand {index} out of range [0, {self.n_joint_errands})")
        digits = np.array([(index // (2 * self.m) ** k) % (2 * self.m) for k in range(self.n)])
        return digits // 2, digits % 2

    def _need_physics(self, what: str) -> None:
        if self.abstract:
            raise ActionError(f"{what}: the abstract factory has no errands or physics rounds")

    def round_key(self, dest, qc) -> str:
        """The physics cache's key of joint errand ``(dest, qc)`` (see ``PhysicsRunner``)."""
        self._need_physics("round_key")
        return self.physics.round_key(self.joint_errands(np.asarray(dest), np.asarray(qc)))

    def run_errand(self, dest, qc) -> tuple[RoundResult, bool]:
        """Drive one joint errand (through the physics cache, as ``step`` does) without
        touching the episode; returns the result and whether it came from the cache."""
        dest, qc = np.asarray(dest, dtype=int), np.asarray(qc, dtype=int)
        if dest.shape != (self.n,) or qc.shape != (self.n,):
            raise ActionError(f"need {self.n} destinations and {self.n} QC flags")
        if not ((0 <= dest) & (dest < self.m)).all() or not np.isin(qc, (0, 1)).all():
            raise ActionError(f"destinations must be in [0, {self.m}) and QC flags 0 or 1")
        result = self.physics.run_round(self.joint_errands(dest, qc))
        return result, self.physics.last_cached

    # -- actions ----------------------------------------------------------------------------
    def decode_action(self, action: int) -> tuple[int, float, int]:
        """Action index -> (warehouse index i, quantity in kg, QC request q).

        ``action = (i * |P| + p) * 2 + q`` with ``i < M``, ``p < |P|``, ``q in {0, 1}``.
        """
        a = int(action)
        if not 0 <= a < self.n_actions:
            raise ActionError(f"action {action!r} out of range [0, {self.n_actions})")
        i, p, q = self._split(a)
        return i, float(self.levels[p]), q

    def _split(self, a: int) -> tuple[int, int, int]:
        """``(i, p, q)`` of ``a = (i * |P| + p) * 2 + q``."""
        levels = self.config.quantity_levels
        return a // (2 * levels), (a // 2) % levels, a % 2

    def encode_action(self, warehouse: int, level: int, qc: int) -> int:
        return (warehouse * self.config.quantity_levels + level) * 2 + qc

    def _check_actions(self, actions: dict) -> np.ndarray:
        if not isinstance(actions, dict):
            raise ActionError(f"actions must be a dict agent -> int, got {type(actions).__name__}")
        unknown = sorted(set(actions) - set(self.agents))
        if unknown:
            raise ActionError(
                f"unknown agent id {unknown[0]!r}; agents are {self.agents[0]}..{self.agents[-1]}"
            )
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ActionError(f"missing action for agent {missing[0]!r}")
        out = np.zeros((self.n, 3), dtype=int)
        for k, agent in enumerate(self.possible_agents):
            a = actions[agent]
            if isinstance(a, np.ndarray) and a.shape == ():
                a = a.item()
            if isinstance(a, bool) or not isinstance(a, int | np.integer):
                raise ActionError(f"action of {agent} must be an integer, got {a!r}")
            if not 0 <= a < self.n_actions:
                raise ActionError(f"action {a} of {agent} out of range [0, {self.n_actions})")
            out[k] = self._split(int(a))
        return out

    def joint_errands(self, dest, qc) -> list[Errand]:
        """One :class:`Errand` per AMR k: [QC bay, defect point if ``qc[k]``], the dock of
        warehouse ``dest[k]``, its home bay: the stops of one decision (docs/model.md)."""
        self._need_physics("joint_errands")
        sc, c = self.scenario, self.scenario.constants
        out = []
        for k in range(self.n):
            stops = []
            if qc[k]:
                stops += [Stop(sc.qc, c["dwell_qc"]), Stop(sc.defect, c["dwell_qc"])]
            stops += [
                Stop(sc.warehouses[dest[k]], c["dwell_dock"]),
                Stop(self.physics.homes[k], c["dwell_dock"]),
            ]
            out.append(Errand(stops))
        return out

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

    # -- rendering hooks (factory3d.render.renderer) ------------------------------------------------------
    def _physics_event(self, kind: str, robots: list[int], sim_time: float) -> None:
        if kind == "cached":  # a known round: its facts are in the result, no image
            log.warning(
                "round %d: a time-out or collision of %s, from the physics cache (no debug "
                "image; debug_replay re-simulates such rounds to draw one)",
                self.t + 1,
                ", ".join(f"amr_{k}" for k in robots),
            )
            return
        path = self._debug_image(kind, robots)
        if path:
            log.warning(
                "round %d: %s of %s at t = %.1f s; debug image %s",
                self.t + 1,
                kind,
                ", ".join(f"amr_{k}" for k in robots),
                sim_time,
                path,
            )
        # no more images (limit reached, or no GL): stop hooking in, so that rounds with
        # collisions or time-outs can come from the physics cache too
        if path is None or len(self.debug_images) >= self.config.max_debug_images:
            if path is not None:
                log.warning(
                    "%d debug images saved, the limit: later collisions and time-outs are "
                    "reported in infos only",
                    len(self.debug_images),
                )
            self.physics.event_callback = None

    def _debug_image(self, kind: str, robots: list[int]) -> str | None:
        """Save a PNG of this moment into ``debug_dir`` (None when no debug_dir or no GL)."""
        if not self.config.debug_dir:
            return None
        if len(self.debug_images) >= self.config.max_debug_images:
            return "(not saved: debug image limit reached)"
        name = f"round{self.t + 1:03d}_{kind}_t{self.physics.sim_time:07.1f}.png"
        try:
            path = self._get_renderer().debug_image(
                self, robots, Path(self.config.debug_dir) / name
            )
        except FactoryError as exc:  # no GL on this machine: say so, keep simulating
            log.warning("no debug image (%s)", exc)
            return None
        self.debug_images.append(path)
        return path

    def _frame_callback(self, sim_time: float) -> None:
        if self.render_mode == "rgb_array" and self._renderer is not None:
            self._renderer.capture(self, sim_time)

    def _get_renderer(self):
        if self._renderer is None:
            self._renderer = self.make_renderer()
        return self._renderer

    def make_renderer(
        self, width: int = 640, height: int = 480, camera: str = "overview", quality: str = "fast"
    ):
        """A renderer of this env: the 3-D :class:`~factory3d.render.renderer.FactoryRenderer`,
        or the abstract factory's :class:`~factory3d.render.schematic.SchematicRenderer` (which
        has one view: ``camera`` and ``quality`` do not apply and are refused if not default)."""
        if self.abstract:
            from factory3d.render.schematic import SchematicRenderer

            if camera != "overview":
                raise ScenarioError(
                    f"camera {camera!r}: the abstract factory has only its schematic view"
                )
            return SchematicRenderer(self, width, height)
        from factory3d.render.renderer import FactoryRenderer

        return FactoryRenderer(self, width, height, camera, quality)

    # -- viewers ------------------------------------------------------------------------------
    def round_snapshot(self) -> dict:
        """What a viewer shows now, as copies: the round (1-based) of the horizon, seconds
        simulated in this round, the reward so far, AMR loads, precisions and errands (None
        before the first round), warehouse loads and capacities."""
        dest, qc = self.current_errand if self.current_errand is not None else (None, None)
        return {
            "round": min(self.t + 1, self.horizon),
            "horizon": self.horizon,
            "round_time": float(self.physics.sim_time),
            "reward_total": float(self._reward_total),
            "scheme": self.scheme_name,
            "amr_load": self.c_amr.copy(),
            "amr_capacity": self.c_amr_max,
            "amr_precision": self.p_amr.copy(),
            "destination": None if dest is None else np.array(dest, int),
            "qc": None if qc is None else np.array(qc, int),
            "warehouse_load": self.c_wh.copy(),
            "warehouse_capacity": self.c_wh_max.copy(),
        }

    def set_renderer(self, renderer) -> None:
        """Draw ``render()`` and the frames of rounds in progress with ``renderer``."""
        self._renderer = renderer
