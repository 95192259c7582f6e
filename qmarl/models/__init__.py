"""What a scheme is made of: the observation/action codec of the factory's spaces
(:mod:`~qmarl.models.codec`), the quantum and classical actor and critic networks
(:mod:`~qmarl.models.nets`), the look-ahead planner policy (:mod:`~qmarl.models.lookahead`) and
the registry of the paper's five schemes plus the rule and the planner
(:mod:`~qmarl.models.schemes`). Builds on :mod:`qmarl.quantum`; knows nothing of training."""
