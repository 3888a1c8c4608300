"""Errors raised at the boundary (builders, log readers, specs, the CLI).

Every error about what a user handed in derives from :class:`InputError`, itself a
``ValueError``: the CLI turns it into one line on stderr and exit status 2. A fit that fails
on input it accepted (a cost that is not finite, linear algebra that breaks down) raises
:class:`FitError`: one line and exit status 3.
"""


class InputError(ValueError):
    """Bad input from a user: a file, a spec, an argument. The message is one line."""


class LogError(InputError):
    """A log file cannot be read as asked: the message names the file, channel and time."""


class SpecError(InputError):
    """A fit, sweep or simulation spec has an unknown key or a bad value: the message names the key."""


class FitError(RuntimeError):
    """A fit failed numerically on a log it accepted; the message names the log and the stage."""


def read_toml(path, what: str) -> dict:
    """The TOML file ``path`` as a dict; a SpecError naming ``what`` (e.g. "fit spec") and the file
    where it is missing, unreadable or not valid TOML (not UTF-8 included)."""
    import tomllib

    try:
        with open(path, "rb") as handle:
            return tomllib.load(handle)
    except FileNotFoundError:
        raise SpecError(f"{what} {path}: no such file") from None
    except OSError as error:
        raise SpecError(f"{what} {path}: cannot read it ({error.strerror})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise SpecError(f"{what} {path}: not valid TOML ({error})") from None
