"""``qmarl scenario check|show``: validate a floor plan, or draw it with its routes."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("scenario", help="validate or draw a factory floor plan (MJCF)")
    ss = p.add_subparsers(dest="scenario_command", metavar="ACTION", required=True)
    c = ss.add_parser("check", help="validate a floor plan and print a summary")
    c.add_argument("file", help="a floor-plan MJCF file or a built-in scenario name")
    c.add_argument("--n-amrs", type=int, default=None, help="override the file's n_amrs")
    c.set_defaults(run=check)
    s = ss.add_parser("show", help="draw a top-down picture of a floor plan with its routes")
    s.add_argument("file", help="a floor-plan MJCF file or a built-in scenario name")
    s.add_argument("--out", required=True, help="PNG file to write")
    s.add_argument("--no-routes", action="store_true", help="leave out the planned routes")
    s.set_defaults(run=show)


def show(args: argparse.Namespace) -> int:
    import factory3d

    sc = factory3d.load_scenario(args.file)
    factory3d.draw_plan(sc, args.out, routes=not args.no_routes)
    print(f"wrote {args.out}")
    return 0


def check(args: argparse.Namespace) -> int:
    import factory3d

    sc = factory3d.load_scenario(args.file, n_amrs=args.n_amrs)
    summary = sc.summary()
    planner = sc.planner
    stations = [s for s in sc.stations if s.kind != "pickup"]
    pairs = sum(
        planner.reachable(a.exit, b.entry) for a in stations for b in stations if a is not b
    )
    total = len(stations) * (len(stations) - 1)
    tau_ref = factory3d.reference_time(sc)
    print(f"{summary['file']}: valid")
    print(
        f"  floor {summary['floor'][2] - summary['floor'][0]:.1f} m x "
        f"{summary['floor'][3] - summary['floor'][1]:.1f} m, {summary['obstacles']} obstacles"
    )
    print(f"  AMRs {summary['n_amrs']} of {summary['spawn_poses']} spawn poses")
    for st in sc.stations:
        extra = f", capacity {st.capacity:g} kg" if st.kind == "warehouse" else ""
        print(f"  {st.kind:9s} {st.name:10s} at ({st.pos[0]:6.2f}, {st.pos[1]:6.2f}){extra}")
    print(f"  reachable station pairs: {pairs}/{total}")
    print(f"  tau_ref (bay -> nearest warehouse -> bay, free flow): {tau_ref:.1f} s")
    warnings = sc.jam_warnings()
    for w in warnings:
        print(f"  warning: {w}")
    if not warnings:
        print("  jams: every route has room for one AMR to pass another")
    return 0
