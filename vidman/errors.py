"""Errors in what a user gave (a flag, a config file, a dataset, a run directory).

``vidman`` (``cli.main``) prints these as one line and exits with status 2; any other exception is
a bug in vidman or a library and keeps its traceback. Each is also the builtin a caller expects
(``except ValueError`` still catches an ``InvalidInput``).
"""


class UserError(Exception):
    """Base: the message names the file, key or value at fault and, where there is one, the fix."""


class InvalidInput(UserError, ValueError):
    """A value, file or dataset that exists but is wrong (a bad flag, a malformed JSON, another run's settings)."""


class MissingInput(UserError, FileNotFoundError):
    """A file, directory, dataset or checkpoint that is not there."""
