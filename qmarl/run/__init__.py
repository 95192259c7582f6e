"""Running policies in environments: the env pool and its backends (:mod:`~qmarl.run.envpool`),
the one episode loop (:mod:`~qmarl.run.rollout`), building a run's networks
(:mod:`~qmarl.run.build`), evaluation (:mod:`~qmarl.run.evaluate`), the run directory
(:mod:`~qmarl.run.rundir`) and a toy environment for tests (:mod:`~qmarl.run.toy_env`).
The factory is reached only through the PettingZoo API."""
