"""Planned routes keep clear of inflated obstacles and connect every pair of stations."""

import numpy as np
import pytest

from factory3d import load_scenario
from factory3d.floorplan.planner import path_length
from factory3d.rounds.physics import free_flow_time, speed_profile


@pytest.mark.parametrize("name", ["lcd_factory", "lcd_factory_xl"])
def test_every_station_pair_is_connected_by_a_clear_path(name):
    sc = load_scenario(name)
    grid = sc.planner.grid
    stations = [s for s in sc.stations if s.kind != "pickup"]
    worst = np.inf
    for a in stations:
        for b in stations:
            if a is b:
                continue
            path = sc.leg(a, b)
            assert np.allclose(path[0], a.pos) and np.allclose(path[-1], b.pos)
            clearance = grid.clearance_at(path)
            worst = min(worst, clearance.min())
            steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
            assert steps.max() < 0.35  # dense enough to follow
    assert worst > grid.inflation  # never inside an inflated obstacle


def test_routes_avoid_other_stations_and_keep_right():
    sc = load_scenario("lcd_factory")
    out = sc.leg(sc.spawns[0], sc.warehouses[1])
    back = sc.leg(sc.warehouses[1], sc.spawns[0])
    for other in sc.spawns[1:]:  # no route cuts through another AMR's bay
        assert np.linalg.norm(out - other.pos, axis=1).min() > 0.9
        assert np.linalg.norm(back - other.pos, axis=1).min() > 0.9
    # in the long aisle the two directions use different lanes
    mid_out = out[np.abs(out[:, 0] - 5.0) < 0.2][:, 1].mean()
    mid_back = back[np.abs(back[:, 0] - 5.0) < 0.2][:, 1].mean()
    assert abs(mid_out - mid_back) > 0.6


def test_speed_profile_brakes_to_a_stop_and_free_flow_time_is_consistent():
    sc = load_scenario("lcd_factory")
    path = sc.leg(sc.spawns[0], sc.warehouses[0])
    v = speed_profile(path)
    assert v[-1] == 0 and v.max() <= 1.2 + 1e-9 and (v >= 0).all()
    t = free_flow_time(path)
    assert path_length(path) / 1.2 < t < 1.5 * path_length(path) / 1.2


def test_drive_path_keeps_corners_and_station_ends_and_rounds_inside():
    planner = load_scenario("lcd_factory").planner
    # an L through the open floor near the long aisle: 3 m east, then 3 m north
    a = np.array([3.0, 5.0])
    pts = np.array([a, a + [3.0, 0.0], a + [3.0, 3.0]])
    dense = planner.resample(pts, keep_corners=True)
    assert any(np.allclose(p, pts[1]) for p in dense)  # the corner itself is a sample
    assert np.linalg.norm(np.diff(dense, axis=0), axis=1).max() <= planner.spacing + 1e-9
    path = planner.drive_path(np.vstack([pts[:1], pts]))  # a repeated point is dropped
    assert len(path) == len(dense)
    s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    ends = (s < 0.5) | (s > s[-1] - 1.1)
    assert np.array_equal(path[ends], dense[ends])  # station segments untouched
    clear = planner.grid.clearance_at(path) > planner.grid.inflation
    moved = np.linalg.norm(path - dense, axis=1) > 1e-9
    assert moved.any() and clear[moved].all()  # the corner is cut, where it keeps clearance
    assert np.linalg.norm(path - pts[1], axis=1).min() > 0.2


def test_path_around_costs_what_dijkstra_finds_and_never_enters_a_blocked_cell():
    from scipy.sparse.csgraph import dijkstra

    from factory3d.floorplan.planner import _astar

    planner = load_scenario("lcd_factory_xl").planner
    g, graph = planner.grid, planner.graph
    rng = np.random.default_rng(3)
    nodes = np.flatnonzero(planner.drivable)
    found = 0
    for _ in range(25):
        blocked = np.zeros((g.ny, g.nx), dtype=bool)
        for c in nodes[rng.integers(len(nodes), size=6)]:  # six robots' discs
            j, i = divmod(int(c), g.nx)
            blocked[max(0, j - 8) : j + 9, max(0, i - 8) : i + 9] = True
        s, t = (int(v) for v in nodes[rng.integers(len(nodes), size=2)])
        if blocked.flat[s] or blocked.flat[t]:
            continue
        masked = graph.copy()
        masked.data[blocked.ravel()[masked.indices]] = 1e9  # edges into blocked cells
        reference = dijkstra(masked, indices=s)[t]
        pred = np.full(graph.shape[0], -1, dtype=np.int64)
        for limit in (400.0, 0.5 * reference if reference < 1e8 else 1.0):
            cost = _astar(graph.indptr, graph.indices, graph.data, blocked.ravel(), s, t,
                          g.nx, g.res, limit, pred)  # fmt: skip
            if reference < limit:
                assert cost == pytest.approx(reference, rel=1e-12)
                walk, seen = [t], 0
                while walk[-1] != s:
                    walk.append(int(pred[walk[-1]]))
                    seen += 1
                    assert seen < graph.shape[0]
                assert not blocked.ravel()[walk].any()
                found += 1
            else:
                assert cost == np.inf  # nothing cheaper than the limit
    assert found >= 15
