"""Shared stations served one AMR at a time: FIFO queues and dock grants.

Warehouse docks, the QC bay and the defect point are shared. An AMR within ``QUEUE_RADIUS``
of path before such a station joins its FIFO queue and holds ``QUEUE_SPACING`` behind the one
ahead of it along its own path (the first waits ``APPROACH_HOLD`` before the busy station);
the dock is granted to the queue head once the previous AMR has driven clear of it. A grant
the holder cannot use, because a robot queued behind it in time stands before it on the
approach, is handed over to that robot (:meth:`DockQueues.hand_over`).
"""

from __future__ import annotations

import math

import numpy as np

from factory3d.floorplan.stations import Station

__all__ = ["DockQueues"]

QUEUE_RADIUS = 7.0  # m of path before a shared station at which an AMR joins its queue
QUEUE_SPACING = 1.4  # m between queued AMRs
APPROACH_HOLD = 1.6  # m before a busy station where the first queued AMR waits
CLEAR_DISTANCE = 1.2  # m from a station at which its last occupant has driven clear


class DockQueues:
    """Queues, occupants and grants of the shared stations during one round of N robots."""

    def __init__(self, stations: list[Station], n: int):
        self.stations = stations
        self.index = {s.name: i for i, s in enumerate(stations)}
        self.queues: list[list[int]] = [[] for _ in stations]
        self.occupant = np.full(len(stations), -1)
        self.occupied: set[int] = set()  # shared stations with an occupant
        self.target = np.full(n, -1)  # index of the shared station a robot drives to, or -1
        self.granted = np.zeros(n, dtype=bool)
        self.needs_dock = np.zeros(n, dtype=bool)  # driving to a shared station not yet granted
        self.seekers: list[int] = []  # the robots that need a dock, by index
        self.joined: dict[str, list[int]] = {}  # shared station -> robots in queue-join order
        self._hold = np.zeros(n)  # what hold() returns, overwritten by the next call

    def head_for(self, k: int, station: Station) -> None:
        """Robot ``k`` starts a leg to ``station``: it needs a grant if the station is shared."""
        self.target[k] = self.index.get(station.name, -1)
        self.granted[k] = self.target[k] < 0
        self.needs_dock[k] = not self.granted[k]
        self.seekers = np.flatnonzero(self.needs_dock).tolist()

    def bound_for(self, station: Station) -> int:
        """How many robots drive to ``station`` or stand at it (0 if it is not shared)."""
        st = self.index.get(station.name, -1)
        return int(np.count_nonzero(self.target == st)) if st >= 0 else 0

    def hold(self, moving: np.ndarray, remaining: np.ndarray) -> np.ndarray | None:
        """Join FIFO queues near shared stations and grant docks; return each robot's hold
        distance before its path's end (-1: go on), or None when nobody has to hold (the
        array is overwritten by the next call)."""
        if not self.seekers:
            return None
        near, go = remaining.tolist(), moving.tolist()
        waiting = [k for k in self.seekers if go[k] and near[k] <= QUEUE_RADIUS]
        if not waiting:
            return None
        hold = self._hold
        hold.fill(-1.0)
        for k in waiting:
            st = self.target[k]
            q = self.queues[st]
            if k not in q:
                q.append(k)
                self.joined.setdefault(self.stations[st].name, []).append(int(k))
            if self.occupant[st] == -1 and q[0] == k:
                self.occupant[st] = k
                self.occupied.add(int(st))
                self.granted[k] = True
                self.needs_dock[k] = False
                self.seekers.remove(k)
                continue
            ahead = q.index(k) + (self.occupant[st] >= 0)
            station = self.stations[st]
            hold[k] = station.radius + APPROACH_HOLD + QUEUE_SPACING * max(ahead - 1, 0)
        return hold

    def hand_over(self, k: int, j: int) -> bool:
        """Robot ``k`` holds the grant of a dock it cannot reach because robot ``j``, queued
        for the same dock, stands in its way (it joined the queue later but got nearer): the
        grant goes to ``j``, and ``k`` waits at the head of the queue. Whether it did."""
        st = self.target[k]
        if st < 0 or self.occupant[st] != k or self.target[j] != st or self.granted[j]:
            return False
        q = self.queues[st]
        if j not in q:
            return False
        q.remove(j)
        if k in q:
            q.remove(k)
        q[0:0] = [j, k]  # (the occupant stays at the head until it arrives)
        self.occupant[st] = j
        self.granted[j], self.needs_dock[j] = True, False
        self.granted[k], self.needs_dock[k] = False, True
        self.seekers = np.flatnonzero(self.needs_dock).tolist()
        return True

    def arrived(self, k: int) -> None:
        """Robot ``k`` reached the end of its leg: it leaves the queue it was in."""
        st = self.target[k]
        if st >= 0 and k in self.queues[st]:
            self.queues[st].remove(k)

    def release(self, pose: np.ndarray, here: list[Station], left: list, done: list) -> None:
        """Free every station whose occupant has driven ``CLEAR_DISTANCE`` clear of it
        (``left[k]``: robot k has finished its dwell there) or finished its errand."""
        for st in list(self.occupied):
            k = int(self.occupant[st])
            station = self.stations[st]
            if done[k] or (
                left[k]
                and here[k].name == station.name
                and math.dist(pose[k, :2], station.pos) > CLEAR_DISTANCE
            ):
                self.occupant[st] = -1
                self.occupied.discard(st)

    def queued(self) -> np.ndarray:
        """Which robots wait in a station's queue (not yet granted its dock)."""
        out = np.zeros(self.target.size, dtype=bool)
        for q in self.queues:
            out[q] = True
        return out & ~self.granted

    def describe(self, k: int) -> str | None:
        """'queued (position p) for' if robot ``k`` waits in a queue, else None."""
        q = self.target[k]
        if q >= 0 and k in self.queues[q] and not self.granted[k]:
            return f"queued (position {self.queues[q].index(k) + 1}) for"
        return None
