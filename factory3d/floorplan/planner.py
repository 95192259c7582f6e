"""Trajectory planning on the floor plan: occupancy grid, shortest paths, drivable lanes.

1. :class:`OccupancyGrid` rasterises every static obstacle footprint (boxes, cylinders,
   spheres, capsules, ellipsoids; meshes by the convex hull of their trimesh footprint) at
   ``resolution`` metres and computes each free cell's clearance (distance to the nearest
   obstacle, scipy's exact Euclidean distance transform). Cells with clearance below the AMR's
   circumscribed radius plus a margin are inflated (not drivable).
2. :class:`RoutePlanner` runs Dijkstra (scipy's csgraph) on the 8-connected drivable cells from
   every station's exit point, with a step cost that grows as clearance drops below
   ``preferred_clearance`` (paths keep to the middle of aisles). Paths are cached per pair.
   Station lanes (the docked AMR's place) are keep-out zones: routes end at their entry and
   start at their exit but never cut across a dock or a parked AMR's bay.
3. Each grid path is shortened by line-of-sight shortcuts that never lower its clearance, then
   shifted right of the direction of travel by up to ``lane_offset`` (right-hand traffic, so two
   AMRs meeting in an aisle pass each other), tapered to zero at both ends, and resampled.
4. A leg between stations (:meth:`RoutePlanner.drive_path`) joins the station segments to the
   route, resamples it keeping its corners and rounds the corners by a moving average wherever
   that keeps clearance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from matplotlib.path import Path as MplPath
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from factory3d.numerics import kernel, moving_average

__all__ = ["Footprint", "OccupancyGrid", "RoutePlanner", "path_length"]

FLOOR_EDGE = -2
FREE = -1
START_REACH = 0.6  # m from its start within which path_around finds its first usable cell


@kernel
def _astar(indptr, indices, weights, blocked, s, t, nx, res, limit, pred) -> float:
    """A* from node ``s`` to node ``t`` of the grid graph (CSR arrays; node ``j * nx + i`` is
    cell (j, i), ``res`` metres wide) that never enters a ``blocked`` node: the cost of the
    cheapest path, or inf if none costs less than ``limit``; ``pred`` gets each settled node's
    predecessor. The heuristic is the straight-line distance, a lower bound of every step's
    cost (its length times a clearance weight >= 1), so the first path found is the cheapest
    and the search stops once the cheapest open estimate reaches ``limit``."""
    n = indptr.size - 1
    g = np.full(n, np.inf)
    closed = np.zeros(n, dtype=np.bool_)
    ti, tj = t % nx, t // nx
    heap_f = np.empty(256)
    heap_n = np.empty(256, dtype=np.int64)
    size = 1
    g[s] = 0.0
    heap_f[0] = res * math.sqrt(float((s % nx - ti) ** 2 + (s // nx - tj) ** 2))
    heap_n[0] = s
    while size:
        f, u = heap_f[0], heap_n[0]
        size -= 1  # pop: the last entry sifts down from the root
        lf, ln = heap_f[size], heap_n[size]
        k = 0
        while True:
            c = 2 * k + 1
            if c >= size:
                break
            if c + 1 < size and heap_f[c + 1] < heap_f[c]:
                c += 1
            if heap_f[c] >= lf:
                break
            heap_f[k], heap_n[k] = heap_f[c], heap_n[c]
            k = c
        if size:
            heap_f[k], heap_n[k] = lf, ln
        if closed[u]:
            continue
        if f >= limit:
            return np.inf
        if u == t:
            return g[t]
        closed[u] = True
        for e in range(indptr[u], indptr[u + 1]):
            v = indices[e]
            if blocked[v] or closed[v]:
                continue
            d = g[u] + weights[e]
            if d < g[v]:
                g[v] = d
                pred[v] = u
                fv = d + res * math.sqrt(float((v % nx - ti) ** 2 + (v // nx - tj) ** 2))
                if size == heap_f.size:  # grow
                    heap_f = np.concatenate((heap_f, np.empty(size)))
                    heap_n = np.concatenate((heap_n, np.empty(size, dtype=np.int64)))
                k = size  # push: sift up
                size += 1
                while k:
                    parent = (k - 1) // 2
                    if heap_f[parent] <= fv:
                        break
                    heap_f[k], heap_n[k] = heap_f[parent], heap_n[parent]
                    k = parent
                heap_f[k], heap_n[k] = fv, v
    return np.inf


@kernel
def _segment_clear(a0, a1, b0, b1, n, x0, y0, res, free, clearance, min_clearance) -> bool:
    """Whether every cell under ``n`` evenly spaced points from a to b (both ends, as
    ``np.linspace`` places them, bit for bit) is ``free`` with at least ``min_clearance``."""
    ny, nx = free.shape
    div = n - 1
    d0, d1 = b0 - a0, b1 - a1
    s0, s1 = d0 / div, d1 / div
    flat = s0 == 0.0 or s1 == 0.0  # (np.linspace then scales k / div by the difference)
    for k in range(n):
        if k == div:
            p0, p1 = b0, b1
        elif flat:
            p0, p1 = k / div * d0 + a0, k / div * d1 + a1
        else:
            p0, p1 = k * s0 + a0, k * s1 + a1
        i = min(max(int((p0 - x0) / res), 0), nx - 1)
        j = min(max(int((p1 - y0) / res), 0), ny - 1)
        if not free[j, i] or clearance[j, i] < min_clearance:
            return False
    return True


@dataclass
class Footprint:
    """A static obstacle's 2D footprint: a polygon (k, 2) or a circle (center, radius)."""

    name: str
    polygon: np.ndarray | None = None
    center: np.ndarray | None = None
    radius: float = 0.0

    def bounds(self) -> tuple[float, float, float, float]:
        if self.polygon is not None:
            lo, hi = self.polygon.min(0), self.polygon.max(0)
            return lo[0], lo[1], hi[0], hi[1]
        c, r = self.center, self.radius
        return c[0] - r, c[1] - r, c[0] + r, c[1] + r


class OccupancyGrid:
    """Obstacle labels and clearance on a regular grid over the floor rectangle."""

    def __init__(
        self,
        bounds: tuple[float, float, float, float],
        footprints: list[Footprint],
        robot_radius: float,
        resolution: float = 0.1,
        margin: float = 0.05,
    ):
        self.x0, self.y0, x1, y1 = bounds
        self.res = resolution
        self.nx = max(1, int(round((x1 - self.x0) / resolution)))
        self.ny = max(1, int(round((y1 - self.y0) / resolution)))
        self.footprints = footprints
        self.inflation = robot_radius + margin
        label = np.full((self.ny, self.nx), FREE, dtype=np.int32)
        xs = self.x0 + (np.arange(self.nx) + 0.5) * resolution
        ys = self.y0 + (np.arange(self.ny) + 0.5) * resolution
        for k, fp in enumerate(footprints):
            bx0, by0, bx1, by1 = fp.bounds()
            i0, i1 = np.searchsorted(xs, bx0 - resolution), np.searchsorted(xs, bx1 + resolution)
            j0, j1 = np.searchsorted(ys, by0 - resolution), np.searchsorted(ys, by1 + resolution)
            if i1 <= i0 or j1 <= j0:
                continue
            gx, gy = np.meshgrid(xs[i0:i1], ys[j0:j1])
            if fp.polygon is not None:
                pts = np.column_stack([gx.ravel(), gy.ravel()])
                inside = MplPath(fp.polygon).contains_points(pts, radius=1e-9).reshape(gx.shape)
            else:
                inside = (gx - fp.center[0]) ** 2 + (gy - fp.center[1]) ** 2 <= fp.radius**2
            sub = label[j0:j1, i0:i1]
            sub[inside & (sub == FREE)] = k
        # the floor's edge is an obstacle too: pad with a ring of FLOOR_EDGE cells
        padded = np.pad(label, 1, constant_values=FLOOR_EDGE)
        dist, (iy, ix) = ndimage.distance_transform_edt(padded == FREE, return_indices=True)
        self.label = label
        self.clearance = dist[1:-1, 1:-1] * resolution
        self.nearest = padded[iy, ix][1:-1, 1:-1]  # label of the closest obstacle cell
        self.free = self.clearance > self.inflation

    # -- coordinates -------------------------------------------------------------------------
    def cell(self, p) -> tuple[int, int]:
        """(row, col) of a world point (clipped to the grid)."""
        i = int(np.clip((p[0] - self.x0) / self.res, 0, self.nx - 1))
        j = int(np.clip((p[1] - self.y0) / self.res, 0, self.ny - 1))
        return j, i

    def point(self, j, i) -> np.ndarray:
        return np.array([self.x0 + (i + 0.5) * self.res, self.y0 + (j + 0.5) * self.res])

    def cells(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) of world points (k, 2), clipped to the grid."""
        i = np.clip(((pts[:, 0] - self.x0) / self.res).astype(int), 0, self.nx - 1)
        j = np.clip(((pts[:, 1] - self.y0) / self.res).astype(int), 0, self.ny - 1)
        return j, i

    def segment(self, a, b) -> np.ndarray:
        """Points along a-b at half-cell spacing (both ends included)."""
        n = max(2, int(math.ceil(math.hypot(b[0] - a[0], b[1] - a[1]) / (self.res / 2))) + 1)
        return np.linspace(a, b, n)

    def clearance_at(self, pts: np.ndarray) -> np.ndarray:
        """Clearance (m) at world points (k, 2)."""
        return self.clearance[self.cells(pts)]

    def inside(self, p) -> bool:
        return self.x0 <= p[0] <= self.x0 + self.nx * self.res and self.y0 <= p[1] <= (
            self.y0 + self.ny * self.res
        )

    def blocker(self, p) -> str:
        """Name of the obstacle closest to world point ``p`` (or 'the floor edge')."""
        j, i = self.cell(p)
        k = self.nearest[j, i]
        return "the floor edge" if k < 0 else f"geom '{self.footprints[k].name}'"

    def segment_clear(self, a, b, min_clearance: float) -> bool:
        """True when every cell on the segment a-b has at least ``min_clearance``."""
        return bool((self.clearance_at(self.segment(a, b)) >= min_clearance).all())


def path_length(points: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


class RoutePlanner:
    """Shortest drivable paths between points of the floor plan, cached per (source, target)."""

    def __init__(
        self,
        grid: OccupancyGrid,
        preferred_clearance: float = 1.4,
        clearance_weight: float = 3.0,
        lane_offset: float = 0.45,
        spacing: float = 0.2,
        keepout: list[tuple[np.ndarray, np.ndarray, float]] = (),
    ):
        self.grid, self.lane_offset, self.spacing = grid, lane_offset, spacing
        g = grid
        ny, nx = g.ny, g.nx
        self.drivable = g.free.copy()
        xs = g.x0 + (np.arange(nx) + 0.5) * g.res
        ys = g.y0 + (np.arange(ny) + 0.5) * g.res
        px, py = np.meshgrid(xs, ys)
        for a, b, radius in keepout:  # station lanes: routes may end at them, never cross them
            ab = np.subtract(b, a)
            length2 = max(ab[0] * ab[0] + ab[1] * ab[1], 1e-12)
            t = np.clip(((px - a[0]) * ab[0] + (py - a[1]) * ab[1]) / length2, 0, 1)
            near = (px - a[0] - t * ab[0]) ** 2 + (py - a[1] - t * ab[1]) ** 2 <= radius**2
            self.drivable &= ~near
        idx = np.arange(ny * nx).reshape(ny, nx)
        cost = 1.0 + clearance_weight * np.clip(
            (preferred_clearance - g.clearance) / preferred_clearance, 0, 1
        )
        rows, cols, w = [], [], []
        for dj, di in ((0, 1), (1, 0), (1, 1), (1, -1)):
            j0, j1 = max(0, -dj), ny - max(0, dj)
            i0, i1 = max(0, -di), nx - max(0, di)
            a = (slice(j0, j1), slice(i0, i1))
            b = (slice(j0 + dj, j1 + dj), slice(i0 + di, i1 + di))
            free = self.drivable
            ok = free[a] & free[b]
            if dj and di:  # no corner cutting past inflated cells
                ok &= free[j0 + dj : j1 + dj, i0:i1] & free[j0:j1, i0 + di : i1 + di]
            step = g.res * math.hypot(dj, di)
            rows.append(idx[a][ok])
            cols.append(idx[b][ok])
            w.append(step * 0.5 * (cost[a][ok] + cost[b][ok]))
        r, c, ww = np.concatenate(rows), np.concatenate(cols), np.concatenate(w)
        self.graph = csr_matrix(
            (np.concatenate([ww, ww]), (np.concatenate([r, c]), np.concatenate([c, r]))),
            shape=(ny * nx, ny * nx),
        )
        self._trees: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._cache: dict[tuple, np.ndarray | None] = {}

    def _node(self, p) -> int:
        j, i = self.grid.cell(p)
        return j * self.grid.nx + i

    def _tree(self, source: int):
        if source not in self._trees:
            dist, pred = dijkstra(self.graph, indices=source, return_predecessors=True)
            self._trees[source] = (dist, pred)
        return self._trees[source]

    def reachable(self, a, b) -> bool:
        """Whether a drivable path exists from point a to point b."""
        s, t = self._node(a), self._node(b)
        if not (self.drivable.flat[s] and self.drivable.flat[t]):
            return False
        return bool(np.isfinite(self._tree(s)[0][t]))

    def grid_path(self, a, b) -> np.ndarray | None:
        """Cell-centre path from a to b (k, 2), or None when unreachable."""
        s, t = self._node(a), self._node(b)
        if not self.reachable(a, b):
            return None
        pred = self._tree(s)[1]
        nodes = [t]
        while nodes[-1] != s:
            nodes.append(pred[nodes[-1]])
        nodes.reverse()
        j, i = np.divmod(np.asarray(nodes), self.grid.nx)
        pts = np.column_stack(
            [self.grid.x0 + (i + 0.5) * self.grid.res, self.grid.y0 + (j + 0.5) * self.grid.res]
        )
        pts[0], pts[-1] = a, b
        return pts

    def path_around(self, a, b, blocked: np.ndarray, limit: float) -> np.ndarray | None:
        """A shortened grid path (k, 2) from point ``a`` to point ``b`` through drivable cells
        that are not ``blocked`` (a (ny, nx) mask, e.g. cells near other robots), or None if
        none costs less than ``limit`` (its cost: metres weighted by clearance; found by A*).

        ``a`` may lie in a cell that is not drivable (a robot leaving a bay's lane): the path
        starts at the nearest usable cell within ``START_REACH``."""
        g = self.grid
        free = self.drivable & ~blocked
        t = self._node(b)
        if not free.flat[t]:
            return None
        s = self._nearest_free(a, free)
        if s is None:
            return None
        graph = self.graph
        pred = np.empty(graph.shape[0], dtype=np.int64)
        cost = _astar(
            graph.indptr, graph.indices, graph.data, blocked.ravel(), s, t, g.nx, g.res, limit, pred
        )
        if not cost < limit:
            return None
        nodes = [t]
        while nodes[-1] != s:
            nodes.append(pred[nodes[-1]])
        j, i = np.divmod(np.asarray(nodes[::-1]), g.nx)
        pts = np.column_stack([g.x0 + (i + 0.5) * g.res, g.y0 + (j + 0.5) * g.res])
        pts = np.vstack([np.asarray(a, float)[None], pts])
        pts[-1] = b
        return self._shortcut(pts, free)

    def _nearest_free(self, p, free: np.ndarray) -> int | None:
        """The node of the ``free`` cell nearest to point ``p`` within ``START_REACH``."""
        g = self.grid
        j, i = g.cell(p)
        r = int(math.ceil(START_REACH / g.res))
        j0, i0 = max(0, j - r), max(0, i - r)
        window = free[j0 : j + r + 1, i0 : i + r + 1]
        jj, ii = np.nonzero(window)
        if not len(jj):
            return None
        d2 = (jj + j0 - j) ** 2 + (ii + i0 - i) ** 2
        k = int(np.argmin(d2))
        if d2[k] * g.res * g.res > START_REACH * START_REACH:
            return None
        return int((jj[k] + j0) * g.nx + ii[k] + i0)

    def _shortcut(self, pts: np.ndarray, drivable: np.ndarray | None = None) -> np.ndarray:
        """Greedy line-of-sight shortening that keeps the path's own minimum clearance (over
        ``drivable`` cells, the planner's own by default).

        From each kept point, the farthest visible later point is found by doubling the jump
        and then bisecting (visibility along a grid path is nearly monotone), so a path of k
        cells costs O(k log k) segment checks instead of O(k^2).
        """
        clear = self.grid.clearance_at(pts)
        last = len(pts) - 1

        def visible(k: int, m: int) -> bool:
            return self._segment_drivable(
                pts[k], pts[m], min(clear[k : m + 1].min(), 1.4), drivable
            )

        out, k = [pts[0]], 0
        while k < last:
            step, best = 1, k + 1
            while k + step <= last and visible(k, k + step):
                best = k + step
                step *= 2
            lo, hi = best, min(k + step, last + 1)
            while hi - lo > 1:
                mid = (lo + hi) // 2
                if visible(k, mid):
                    lo = mid
                else:
                    hi = mid
            best = lo
            out.append(pts[best])
            k = best
        return np.asarray(out)

    def _segment_drivable(self, a, b, min_clearance: float, drivable=None) -> bool:
        """Whether the cells under segment a-b (:meth:`OccupancyGrid.segment`'s points) are
        all ``drivable`` (the planner's own by default) with ``min_clearance``."""
        g = self.grid
        n = max(2, int(math.ceil(math.hypot(b[0] - a[0], b[1] - a[1]) / (g.res / 2))) + 1)
        free = self.drivable if drivable is None else drivable
        return _segment_clear(
            float(a[0]), float(a[1]), float(b[0]), float(b[1]), n, g.x0, g.y0, g.res, free,
            g.clearance, float(min_clearance),
        )  # fmt: skip

    def resample(self, pts: np.ndarray, keep_corners: bool = False) -> np.ndarray:
        """Points every ``spacing`` metres along the polyline ``pts`` (also its own corners,
        without repeated points, when ``keep_corners``)."""
        if keep_corners:
            pts = pts[np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-6])]
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        s = np.concatenate([[0], np.cumsum(seg)])
        n = max(2, int(math.ceil(s[-1] / self.spacing)) + 1)
        q = np.linspace(0, s[-1], n)
        if keep_corners:
            q = np.union1d(q, s)
        return np.column_stack([np.interp(q, s, pts[:, 0]), np.interp(q, s, pts[:, 1])])

    def round_corners(
        self,
        pts: np.ndarray,
        window: int = 15,
        keep_start: float = 0.5,
        keep_end: float = 1.1,
        free: np.ndarray | None = None,
    ) -> np.ndarray:
        """Moving-average corner rounding, keeping the straight station segments at both ends
        (the drive-in whole, so AMRs dock aligned) and every point that would lose clearance
        (or, given a ``free`` mask of cells, leave it)."""
        if len(pts) < window + 2:
            return pts
        half = window // 2
        padded = np.pad(pts, ((half, half), (0, 0)), mode="edge")
        smooth = np.column_stack([moving_average(padded[:, i], window) for i in (0, 1)])
        s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        fixed = (s < keep_start) | (s > s[-1] - keep_end)
        if free is None:
            fixed |= self.grid.clearance_at(smooth) <= self.grid.inflation
        else:
            fixed |= ~free[self.grid.cells(smooth)]
        return np.where(fixed[:, None], pts, smooth)

    def drive_path(self, pts: np.ndarray) -> np.ndarray:
        """What an AMR follows along the polyline ``pts`` (a route with its station segments):
        resampled at ``spacing`` keeping its corners, then the corners rounded."""
        return self.round_corners(self.resample(pts, keep_corners=True))

    def _lane(self, pts: np.ndarray, taper: float = 1.2) -> np.ndarray:
        """Shift right of travel by up to ``lane_offset``, within clearance, tapered at the ends."""
        if len(pts) < 3 or self.lane_offset <= 0:
            return pts
        tangent = np.gradient(pts, axis=0)
        tangent /= np.linalg.norm(tangent, axis=1, keepdims=True) + 1e-12
        right = np.column_stack([tangent[:, 1], -tangent[:, 0]])
        s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        ramp = np.clip(np.minimum(s, s[-1] - s) / taper, 0, 1)
        room = np.clip(self.grid.clearance_at(pts) - self.grid.inflation - 0.05, 0, None)
        offset = np.minimum(self.lane_offset, room) * ramp
        offset = moving_average(np.pad(offset, 3, mode="edge"), 7)
        shifted = pts + offset[:, None] * right
        ok = self.drivable[self.grid.cells(shifted)] | (ramp < 1)
        shifted[~ok] = pts[~ok]
        return shifted

    def route(self, a, b) -> np.ndarray | None:
        """A drivable, lane-shifted, resampled path from point a to point b (cached)."""
        key = (tuple(np.round(a, 3)), tuple(np.round(b, 3)))
        if key not in self._cache:
            raw = self.grid_path(np.asarray(a, float), np.asarray(b, float))
            self._cache[key] = (
                None if raw is None else self._lane(self.resample(self._shortcut(raw)))
            )
        return self._cache[key]
