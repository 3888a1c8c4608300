"""The subcommands of ``omnijax`` (see :mod:`omnijax.cli`), and the argument helpers they share."""

from __future__ import annotations

import argparse


def positive_int(text: str) -> int:
    """argparse type: an integer ≥ 1 (the error names the value given)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return value


def add_cpu_devices(parser: argparse.ArgumentParser, what: str, cap: str = "") -> None:
    """``--cpu-devices N``: the host devices ``what`` is sharded over (``omnijax.sharding.split_cpu``);
    ``cap`` words a limit on the default (", at most one per log")."""
    parser.add_argument("--cpu-devices", type=positive_int, metavar="N",
                        help=f"split the CPU into N JAX devices {what} sharded over (default: one per usable "
                             f"core{cap}, unless XLA_FLAGS sets a host device count)")
