"""Exceptions with messages meant for users: each names the file, clip or field at fault."""


class BmocapError(Exception):
    """Base class; the CLI prints the message and exits with status 2."""


class DataError(BmocapError):
    """A file or clip is missing, unreadable or has the wrong shape or values."""


class ConfigError(BmocapError):
    """A configuration value or command-line option is invalid."""
