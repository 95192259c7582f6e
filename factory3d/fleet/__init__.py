"""The fleet controller: one round of every AMR's errand (:mod:`.errand` in, a result out),
driven by :mod:`.controller` with the layers it stacks: path following (:mod:`.kinematics`),
the drive models (:mod:`.drives`), dock queues (:mod:`.docks`), yielding and jam resolution
(:mod:`.traffic`) and the safety envelope (:mod:`.safety`). Builds on the floor plan
(:mod:`factory3d.floorplan`); never on MuJoCo's stepping, which :mod:`factory3d.rounds` owns."""
