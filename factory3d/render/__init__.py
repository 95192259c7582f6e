"""Rendering: the headless GL backend (:mod:`.gl`, chosen before MuJoCo is imported), offscreen
frames and videos of rounds (:mod:`.renderer`) and the top-down plan picture
(:mod:`.plan_image`). Builds on :mod:`factory3d.rounds` (the composed model)."""
