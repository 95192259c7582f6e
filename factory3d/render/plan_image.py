"""A top-down picture of a floor plan: obstacles, the occupancy grid, stations and routes."""

from __future__ import annotations

import os

import numpy as np

from factory3d.floorplan.scenario import Scenario

__all__ = ["draw_plan"]

KIND_COLORS = {
    "pickup": "#3b7dd8",
    "warehouse": "#2a9d4b",
    "qc": "#b04fc0",
    "defect": "#d03a3a",
    "spawn": "#e08a1e",
}


def draw_plan(scenario: Scenario, out: str | os.PathLike, routes: bool = True, dpi: int = 110):
    """Write a PNG of the plan: free/inflated/obstacle cells, stations with their drive-through
    arrows, and (``routes``) the planned legs bay -> every station -> bay of the first AMR."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = scenario.planner.grid
    x0, y0 = g.x0, g.y0
    x1, y1 = x0 + g.nx * g.res, y0 + g.ny * g.res
    img = np.where(g.label >= 0, 0.15, np.where(scenario.planner.drivable, 1.0, 0.72))
    w = 11.0
    fig, ax = plt.subplots(figsize=(w, w * (y1 - y0) / (x1 - x0) + 0.6))
    ax.imshow(img, origin="lower", cmap="gray", extent=[x0, x1, y0, y1], vmin=0, vmax=1)
    if routes:
        home = scenario.spawns[0]
        targets = [*scenario.warehouses, scenario.qc, scenario.defect]
        for st in targets:
            for a, b, color in ((home, st, "#1f5fbf"), (st, home, "#c0392b")):
                path = scenario.leg(a, b)
                ax.plot(path[:, 0], path[:, 1], "-", color=color, lw=1.0, alpha=0.8)
    for st in scenario.stations:
        c = KIND_COLORS[st.kind]
        ax.plot(*st.pos, "o", color=c, ms=7)
        if st.kind != "pickup":
            d = st.exit - st.entry
            ax.arrow(*st.entry, *d, width=0.04, head_width=0.25, color=c, length_includes_head=True)
        label = st.name if st.kind != "spawn" else st.name.split(":")[1]
        ax.annotate(label, st.pos + [0.25, 0.25], fontsize=8, color=c, weight="bold")
    ax.set_title(
        f"{scenario.name}: {scenario.n_warehouses} warehouses, {scenario.n_amrs} AMRs "
        "(black: obstacles, grey: inflated or keep-out, blue/red: routes out/back)",
        fontsize=9,
    )
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    fig.tight_layout()
    tmp = f"{os.fspath(out)}.tmp.png"
    fig.savefig(tmp, dpi=dpi)
    plt.close(fig)
    os.replace(tmp, out)
