"""The ``omnijax`` command: ``fit``, ``inspect``, ``simulate``, ``sweep``, ``demo``.

Each subcommand lives in its own module under :mod:`omnijax.commands` with two functions,
``add_arguments(parser)`` and ``run(args) -> int``; they are imported only when used, so
``omnijax inspect`` does not pay for the fitting code. Bad input (an
:class:`omnijax.errors.InputError`) becomes one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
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


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
