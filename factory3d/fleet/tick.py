"""One control tick of the fleet, compiled (:func:`~factory3d.numerics.kernel`): progress along
the paths, the commands that follow them, the docking alignment, the distance driven and the
waits. The round's state lives in :class:`~factory3d.fleet.controller.FleetRound`; these
functions read and write its arrays in place.

``track`` writes four rows per robot into the round's tick array (``FleetRound.tick_rows``):
:data:`REMAINING` (path length left), :data:`LIMIT` (the speed limit at the progress point),
:data:`V_STOP` (the speed that stops at the path's end or the queue's hold point) and
:data:`STOP_DIST` (the distance to stop in).
"""

from __future__ import annotations

import math

import numpy as np

from factory3d.fleet.docks import QUEUE_RADIUS
from factory3d.fleet.kinematics import TURN_RATE, pure_pursuit, stopping_speed
from factory3d.numerics import cabs, cmul, kernel, np_max, np_min

__all__ = ["add_waits", "advance", "align", "steer", "track"]

STOP_TOL = 0.08  # m, arrival tolerance at a station (of the remaining path)
ARRIVE_CHECK = 0.25  # m of path left from which arrival is checked
NEAR_END, QUEUEING = 1, 2  # flags of a control tick (see track)
CREEP = 0.12  # m/s, the slowest speed when closing the last centimetres to a stop
LOOK_WINDOW = 12  # path points ahead of the last progress point searched for the nearest
ALIGN_GAIN = 2.0  # 1/s: yaw rate per radian of misalignment while dwelling at a station
ALIGN_TOL = 0.02  # rad of misalignment left alone
REMAINING, LIMIT, V_STOP, STOP_DIST = range(4)  # the rows of the tick array (see track)


@kernel
def track(
    z, yaw, moving, seeking, prog, last, path_xy, path_s, path_v, length, v_cmd, per_m, out, look, h
):  # noqa: E501
    """Progress along the paths: each robot's progress point ``prog`` (flat indices, updated)
    moves to the nearest path point in a window of ``LOOK_WINDOW`` ahead (the first nearest,
    as ``argmin``). Writes per robot its heading ``h = e^{i yaw}``, the look-ahead point
    (``per_m`` points per metre, further ahead the faster it drives) and the rows of ``out``:
    ``REMAINING`` (the remaining path length), ``LIMIT`` (the speed limit at the progress
    point), ``V_STOP`` (the speed that stops at the path's end:
    :func:`~factory3d.fleet.kinematics.stopping_speed`) and ``STOP_DIST`` (set to the remaining
    length: the distance to stop in). Returns flags: ``NEAR_END`` if a moving
    robot is within ``ARRIVE_CHECK`` of its path's end, ``QUEUEING`` if a moving robot
    ``seeking`` a shared station's dock is within ``QUEUE_RADIUS`` of it."""
    flags = 0
    for k in range(z.size):
        h[k] = complex(math.cos(yaw[k]), math.sin(yaw[k]))
        p, end = prog[k], last[k]
        best, step = np.inf, 0
        for w in range(LOOK_WINDOW):
            d = path_xy[min(p + w, end)] - z[k]
            dist = cabs(d.real, d.imag)
            if dist < best:
                best, step = dist, w
        p = prog[k] = min(p + step, end)
        out[REMAINING, k] = length[k] - path_s[p]
        out[LIMIT, k] = path_v[p]
        ahead = (0.5 + 0.5 * abs(v_cmd[k])) * per_m + 1
        look[k] = path_xy[min(p + int(ahead), end)]
        out[STOP_DIST, k] = out[REMAINING, k]
        if moving[k] and out[REMAINING, k] < ARRIVE_CHECK:
            flags |= NEAR_END
        if moving[k] and seeking[k] and out[REMAINING, k] <= QUEUE_RADIUS:
            flags |= QUEUEING
    stopping_speed(out[LIMIT], out[REMAINING], STOP_TOL, CREEP, out[V_STOP])
    return flags


@kernel
def advance(pose, z, dist) -> None:
    """The robots' positions ``z = x + iy`` after a tick (as NumPy's ``x + 1j * y``), and the
    distance each drove on it added to ``dist``."""
    for k in range(z.size):
        y = cmul(1j, complex(pose[k, 1], 0.0))
        was, z[k] = z[k], complex(pose[k, 0] + y.real, y.imag)
        d = z[k] - was
        dist[k] += cabs(d.real, d.imag)


@kernel
def add_waits(wait, tick: float, moving, hold, stop_dist, held, vetoed_by, vetoed: bool) -> None:
    """Add ``tick`` to the wait of every moving robot that queues within 0.3 m of its hold
    point, was stopped by yielding (``held``) or braked by the safety envelope."""
    for k in range(wait.size):
        if not moving[k]:
            continue
        waits = (hold[k] >= 0 and stop_dist[k] < 0.3) or held[k]
        if vetoed and not waits:
            for j in range(wait.size):
                waits |= vetoed_by[k, j]
        if waits:
            wait[k] += tick


@kernel
def steer(look, z, h, v_des, v_now, moving, dv_max, dock_yaw, yaw, v, omega) -> None:
    """The commands ``(v, omega)``: pure pursuit of the look-ahead points for the moving
    robots (:func:`~factory3d.fleet.kinematics.pure_pursuit`), the docking alignment
    (:func:`align`) for the others."""
    pure_pursuit(look, z, h, v_des, v_now, moving, dv_max, v, omega)
    align(moving, dock_yaw, yaw, omega)


@kernel
def align(moving, dock_yaw, yaw, omega) -> None:
    """Robots dwelling at a station (or done, in their bay: not ``moving``) turn in place to
    its heading (either way round: the footprint is symmetric), as a docking station aligns
    them, so they do not stick out into the lane; ``omega`` of the others is kept."""
    for k in range(yaw.size):
        if not moving[k]:
            err = (dock_yaw[k] - yaw[k] + np.pi / 2) % np.pi - np.pi / 2
            if abs(err) > ALIGN_TOL:
                omega[k] = np_min(np_max(ALIGN_GAIN * err, -TURN_RATE), TURN_RATE)
