"""The POMDP environment: the paper's load, quality and utility model (:mod:`.logistics`), the
observations (:mod:`.observation`), the env's configuration (:mod:`.config`) and the
PettingZoo ``ParallelEnv`` that decides a round and asks :mod:`factory3d.rounds` to drive it
(:mod:`.factory_env`). The top layer of the package."""
