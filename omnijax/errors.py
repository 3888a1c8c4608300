"""Errors raised at the boundary (builders, log readers, specs, the CLI).

Every error about what a user handed in derives from :class:`InputError`, itself a
``ValueError``: the CLI turns it into one line on stderr and exit status 2.
"""


class InputError(ValueError):
    """Bad input from a user: a file, a spec, an argument. The message is one line."""


class LogError(InputError):
    """A log file cannot be read as asked: the message names the file, channel and time."""


class SpecError(InputError):
    """A fit, sweep or simulation spec has an unknown key or a bad value: the message names the key."""
