"""Export a fit to what a robot's software reads: ros2_control parameters, a URDF inertial, feedforward gains.

``omnijax fit --export ros2_control,urdf,sysid`` writes these files beside ``report.json``; the
functions are in :mod:`omnijax.export.formats` (documented there, with the equations) and are
imported from here on first use, so that the command line can check ``--export`` before it
imports JAX.
"""

from __future__ import annotations

import importlib
from typing import Sequence

from omnijax.errors import InputError

FORMATS = ("ros2_control", "urdf", "sysid")
FILE_NAMES = {"ros2_control": "ros2_control.yaml", "urdf": "inertial.urdf", "sysid": "sysid.json"}
_LAZY = ("check_exportable", "controller_kind", "controller_parameters", "ros2_control_yaml", "urdf_inertial",
         "feedforward_gains", "write_exports")

__all__ = ["FORMATS", "FILE_NAMES", "parse_formats", *_LAZY]


def parse_formats(values: Sequence[str] | None) -> tuple[str, ...]:
    """The export formats named by ``--export`` (repeated or comma-separated), checked, in order, once each."""
    out: list[str] = []
    for value in values or ():
        for name in (part.strip() for part in str(value).split(",")):
            if not name:
                continue
            if name not in FORMATS:
                raise InputError(f"--export: expected one of {', '.join(FORMATS)} (comma-separated), got {name!r}")
            if name not in out:
                out.append(name)
    return tuple(out)


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module("omnijax.export.formats"), name)
    raise AttributeError(f"module 'omnijax.export' has no attribute {name!r}")
