"""The ``omnijax`` command: ``fit``, ``inspect``, ``simulate``, ``sweep``, ``demo``.

Each subcommand lives in its own module under :mod:`omnijax.commands` with two functions,
``add_arguments(parser)`` and ``run(args) -> int``; they are imported only when used, so
``omnijax inspect`` does not pay for the fitting code. Bad input (an
:class:`omnijax.errors.InputError`) becomes one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from omnijax.errors import FitError, InputError

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "fit": ("omnijax.commands.fit", "identify a robot's parameters from an MCAP log"),
    "inspect": ("omnijax.commands.inspect", "list an MCAP log's channels and what a fit would use"),
    "simulate": ("omnijax.commands.simulate", "write a simulated MCAP log and its truth.json"),
    "sweep": ("omnijax.commands.sweep", "evaluate many wheel layouts against many trajectories"),
    "design": ("omnijax.commands.design", "design an excitation trajectory that pins the fit's parameters down"),
    "demo": ("omnijax.commands.demo", "simulate a 4-wheel robot and print wheel speeds and torques"),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The argument parser; only ``command``'s module is imported (the rest are listed)."""
    parser = argparse.ArgumentParser(
        prog="omnijax",
        description="Models and identification of omni- and mecanum-wheel robots.",
    )
    from omnijax import __version__

    parser.add_argument("--version", action="version", version=f"omnijax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, (module_name, help_text) in COMMANDS.items():
        command_parser = sub.add_parser(name, help=help_text, description=help_text)
        if name == command:
            module = importlib.import_module(module_name)
            module.add_arguments(command_parser)
            command_parser.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status (0 ok, 1 failure, 2 bad input, 3 a fit failed)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    command = next((word for word in argv if not word.startswith("-")), None)
    parser = build_parser(command if command in COMMANDS else None)
    args = parser.parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except InputError as error:
        message = " ".join(str(error).split("\n"))
        print(f"omnijax {args.command}: error: {message}", file=sys.stderr)
        return 2
    except FitError as error:
        message = " ".join(str(error).split("\n"))
        print(f"omnijax {args.command}: error: {message}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print("omnijax: interrupted", file=sys.stderr)
        return 130


def entry() -> None:
    """The ``omnijax`` console script: :func:`main` on ``sys.argv``, then the process ends at once.

    After a fit the interpreter's own teardown (collecting every module's objects, JAX's
    backends, XLA's thread pools) took 0.6–0.8 s of a 4–7 s warm ``omnijax fit`` on 2 cores, for
    nothing: the report and plots are written and closed by then. So the script flushes the
    standard streams and the logging handlers and leaves with ``os._exit``; :func:`main` itself,
    called from Python, returns as usual.
    """
    try:
        code = main()
    except SystemExit as exit_:  # argparse's usage errors and --help
        code = exit_.code
        if code is None:
            code = 0
        elif not isinstance(code, int):  # as the interpreter treats sys.exit("message")
            print(code, file=sys.stderr)
            code = 1
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (BrokenPipeError, ValueError):  # a reader that went away, or a closed stream
            code = code or 1
    os._exit(code)


if __name__ == "__main__":  # pragma: no cover
    entry()
