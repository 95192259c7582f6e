"""The floor plan and planning: what a plan is made of (:mod:`.stations`), the MJCF reader
(:mod:`.parse`) and its geometry checks (:mod:`.checks`), the validated :class:`Scenario`
(:mod:`.scenario`) and the occupancy grid and routes (:mod:`.planner`). Builds on
:mod:`factory3d.errors` and :mod:`factory3d.numerics` only."""
