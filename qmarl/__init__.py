"""qmarl: quantum multi-agent actor-critic learning (CTDE), independent of the factory."""

__version__ = "0.1.0"
