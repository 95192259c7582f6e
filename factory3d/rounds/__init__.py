"""Physics rounds and their cache: the MuJoCo model of a plan and its AMRs (:mod:`.compose`),
the runner that steps one round under the fleet controller (:mod:`.physics`), the exact
memo of rounds (:mod:`.cache`) and joint errands for benchmarks (:mod:`.errands`). Builds on
:mod:`factory3d.fleet` and :mod:`factory3d.floorplan`."""
