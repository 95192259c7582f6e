"""Physics rounds that exercise every jam mechanism of the fleet controller, for tests.

:data:`JAM_ROUNDS` are rounds of both drives that, between them, make every mechanism act
(detour, escape, re-route, way out of a bay's lane, dock hand-over, queue cap, back-off):
joint errands found to jam, and one round in which a robot is pushed (moved by hand, as a
collision or a person would) into the lane of a bay whose robot is coming home.
:func:`jam_round_digests` replays them and returns, per round, the SHA-256 of every tick's
controls and of the result, and how often each mechanism acted
(``tests/test_cpu_independence.py`` pins them).
"""

from __future__ import annotations

import contextlib
import hashlib
from dataclasses import dataclass

import numpy as np

from factory3d import RoundResult


@dataclass(frozen=True)
class Push:
    """Robot ``k`` moved by hand to ``(x, y)`` facing ``yaw``, at rest, ``at`` seconds into the
    round (a frame callback every half second, so ``at`` is a multiple of 0.5)."""

    at: float
    k: int
    x: float
    y: float
    yaw: float


@dataclass(frozen=True)
class JamRound:
    """One round: a plan and fleet size, a drive, the joint errand (the env's joint errand by
    index, ``random:I`` for :func:`random_errands` of seed ``[0, I]``, or the stops written
    out as in :func:`errands_from_text`), the plan's ``queue_cap`` if not its own, a push."""

    plan: str
    n_amrs: int
    drive: str
    errand: int | str
    queue_cap: int | None = None
    push: Push | None = None


# default plan, planar, 6 AMRs: with yielding and back-offs alone this joint errand timed out
# after 600 s (amr_2 heading east out of its bay to the QC bay and amr_4 heading west to W1
# met head-on north of the bays, backed off and met again, until the time-out)
HEAD_ON = "W1>spawn:0|W1>spawn:1|qc>defect>W1>spawn:2|W2>spawn:3|W1>spawn:4|W1>spawn:5"
# the default plan's bays lie at y = 0, x = -11.75 + 1.5 k, entered from the south (y = -1.3)
HOME_LANE = "W2>spawn:0|W1>spawn:1|W2>spawn:2|W2>spawn:3|W2>spawn:4|W2>spawn:5"
PARKED_LANE = "W2>spawn:0|W2>spawn:1|W1>spawn:2|W2>spawn:3|W2>spawn:4|W2>spawn:5"

JAM_ROUNDS: dict[str, JamRound] = {
    "head-on (detour)": JamRound("lcd_factory", 6, "planar", HEAD_ON),
    "angled pair (escape)": JamRound("lcd_factory", 6, "planar", 2618),
    "all to W1 (queue cap)": JamRound(
        "lcd_factory", 6, "planar", "|".join(f"W1>spawn:{k}" for k in range(6)), queue_cap=3
    ),
    "pushed off its path (re-route)": JamRound("lcd_factory", 6, "wheels", 656),
    "pushed behind the bays (re-route)": JamRound("lcd_factory", 6, "wheels", 688),
    # amr_5 pushed into bay 1's lane, facing west, while amr_1 comes home from W1 to it
    "pushed into a wanted lane (way out)": JamRound(
        "lcd_factory", 6, "wheels", HOME_LANE, push=Push(20.0, 5, -10.27, -0.66, 3.14)
    ),
    # amr_5 pushed into bay 2's lane, facing west, amr_2 parked in it and nobody driving there
    "pushed beside a parked robot (no way out)": JamRound(
        "lcd_factory", 6, "wheels", PARKED_LANE, push=Push(38.0, 5, -8.75, -0.95, 3.14)
    ),
    "XL queue (dock hand-over)": JamRound("lcd_factory_xl", 12, "planar", "random:51", queue_cap=0),
}


def errands_from_text(scenario, runner, text: str) -> list:
    """Errands written ``W1>spawn:0|qc>defect>W2>spawn:1|...`` (one ``|``-part per AMR)."""
    from factory3d import Errand, Stop

    c = scenario.constants
    by_name = {s.name: s for s in [*scenario.warehouses, scenario.qc, scenario.defect]}
    by_name |= {s.name: s for s in runner.homes}
    dwell = {"qc": c["dwell_qc"], "defect": c["dwell_qc"]}
    return [
        Errand([Stop(by_name[s], dwell.get(s, c["dwell_dock"])) for s in part.split(">")])
        for part in text.split("|")
    ]


@contextlib.contextmanager
def counting_mechanisms():
    """Count, while inside, how often each jam mechanism acted: a detour loaded, an escape
    commanded, a re-route (and a way out of a lane) loaded, a dock grant handed over, a robot
    held in its bay by the queue cap, a back-off."""
    import factory3d.fleet.controller as controller
    import factory3d.fleet.jams as jams
    from factory3d.fleet.docks import DockQueues
    from factory3d.fleet.traffic import Traffic

    counts = dict.fromkeys(
        ("detour", "escape", "reroute", "way_out", "hand_over", "queue_hold", "back_off"), 0
    )
    saved = []

    def patch(owner, name, wrap):
        original = getattr(owner, name)
        saved.append((owner, name, original))
        setattr(owner, name, wrap(original))

    def counted(key, acted):
        def wrap(fn):
            def inner(*a, **k):
                out = fn(*a, **k)
                counts[key] += bool(acted(a, out))
                return out

            return inner

        return wrap

    patch(jams.JamResolver, "detour", counted("detour", lambda a, out: out))
    patch(jams, "escape_command", counted("escape", lambda a, out: out is not None))
    patch(jams.JamResolver, "reroute", counted("reroute", lambda a, out: out))
    patch(jams, "way_out", counted("way_out", lambda a, out: out is not None))
    patch(DockQueues, "hand_over", counted("hand_over", lambda a, out: out))
    patch(
        controller.FleetRound,
        "_queue_on_arrival",
        counted("queue_hold", lambda a, out: a[0].queue_cap and out >= a[0].queue_cap),
    )
    patch(Traffic, "back_off", counted("back_off", lambda a, out: out))
    try:
        yield counts
    finally:
        for owner, name, original in reversed(saved):
            setattr(owner, name, original)


def _digest(arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


def run_round(spec: JamRound) -> tuple[object, dict, list[np.ndarray]]:
    """Round ``spec``: its result, mechanism counts and every tick's controls (physics cache
    off)."""
    from factory3d import PhysicsRunner, load_scenario, make_env
    from factory3d.rounds.errands import random_errands

    if isinstance(spec.errand, int):  # the env's joint errand
        env = make_env(spec.plan, drive=spec.drive, physics_cache="off", n_amrs=spec.n_amrs)
        env.reset(seed=0)
        sc, runner = env.scenario, env.physics
        errands = env.joint_errands(*env.joint_errand(spec.errand))
    else:
        sc = load_scenario(spec.plan, n_amrs=spec.n_amrs)
        runner = PhysicsRunner(sc, drive=spec.drive)
        if spec.errand.startswith("random:"):
            seed = [0, int(spec.errand[7:])]
            errands = random_errands(sc, runner, np.random.default_rng(seed))
        else:
            errands = errands_from_text(sc, runner, spec.errand)
    callback = None
    if spec.push is not None:
        runner.frame_interval, callback = 0.5, _pusher(runner, spec.push)
    runner.control_log = []
    cap = sc.constants["queue_cap"]  # (a built-in plan's scenario is shared: put it back)
    sc.constants["queue_cap"] = cap if spec.queue_cap is None else spec.queue_cap
    try:
        with counting_mechanisms() as counts:
            result = runner.run_round(errands, callback)
    finally:
        sc.constants["queue_cap"] = cap
    return result, dict(counts), runner.control_log


def _pusher(runner, push: Push):
    def frame(now: float) -> None:
        if abs(now - push.at) < 1e-6:
            runner.motion.park(
                runner.data.qpos, runner.fm.qpos_adr[push.k], push.x, push.y, push.yaw
            )
            runner.data.qvel[:] = 0.0

    return frame


def jam_round_digests() -> dict[str, dict]:
    """Per round of :data:`JAM_ROUNDS`: the digests of its controls and result, and its
    mechanism counts."""
    out = {}
    for name in JAM_ROUNDS:
        result, counts, ctrl = run_round(JAM_ROUNDS[name])
        fields = [np.atleast_1d(np.asarray(getattr(result, f))) for f in _NUMERIC_FIELDS]
        out[name] = {
            "ticks": len(ctrl),
            "controls": _digest(ctrl),
            "result": _digest(fields),
            "sim_time": repr(float(result.sim_time)),
            "mechanisms": counts,
        }
    return out


_NUMERIC_FIELDS = tuple(  # every field of RoundResult but its texts and orders
    name
    for name, f in RoundResult.__dataclass_fields__.items()
    if f.type not in ("str", "dict[str, list[int]]")
)
