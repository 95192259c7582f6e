"""Learning: the CTDE trainer of the paper's Algorithm 1 (:mod:`~qmarl.learn.trainer`), its
advantage estimators (:mod:`~qmarl.learn.advantage`) and the planner as a teacher
(:mod:`~qmarl.learn.teacher`)."""
