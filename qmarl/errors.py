"""Exceptions of the learner. The CLI turns them into a one-line message and exit code 2."""


class QmarlError(Exception):
    """Base class: a user-facing error with a one-line message naming what is wrong."""


class ConfigError(QmarlError):
    """A configuration file, key or value is invalid."""


class CheckpointError(QmarlError):
    """A checkpoint is missing, corrupt, or does not match the run."""
