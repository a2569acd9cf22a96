"""Typed errors. Library code raises these with a message a user can act on; the CLI turns
them into one red line on stderr and a non-zero exit (a traceback only with ``--debug``)."""


class SMV2DError(Exception):
    """Base class of every error the toolkit reports to a user."""


class ConfigError(SMV2DError, ValueError):
    """A config file, preset name or ``--set`` override is invalid."""


class DataError(SMV2DError):
    """A dataset root, table, image or split is missing or malformed."""


class CheckpointError(SMV2DError):
    """A checkpoint is missing, corrupt or does not match the requested model."""


class NotBuiltError(SMV2DError):
    """A capability the CLI names but that is not implemented yet."""
