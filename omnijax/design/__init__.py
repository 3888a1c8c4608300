"""Excitation design: the trajectory to drive so that a fit pins every parameter down, within the robot's limits.

>>> from omnijax.design import load_spec, from_spec      # doctest: +SKIP
>>> design = from_spec(load_spec("data/design_omni3.toml"))   # doctest: +SKIP
>>> design.relative_errors["wheel_inertia"]                   # doctest: +SKIP

A reference is sums of sines in x, y and φ on fixed frequencies, faded in from rest, with a
steady turn (:mod:`~omnijax.design.trajectory`). Its information — the Jacobians of the fit's
residual streams (the odometry against the pose, the wrench balance against the torques) on
the noise-free log it would give, whitened by the log's noise (:mod:`~omnijax.design.information`)
— is maximised by :func:`excitation` (optax's Adam with a schedule, ``jax.grad`` through the
model and the information; D-optimal, or A-optimal on named parameters) under smooth penalties
on the limits (:mod:`~omnijax.design.limits`: wheel speed, wheel torque or motor current,
voltage and duty through an actuator, body speed, acceleration, turn rate, angular
acceleration, the arena), and projected onto them at the end. The predicted standard errors
are H⁻¹'s with the error the fit's odometry integration leaves on the motion counted as the
fit's sandwich counts it, beside that error's bias (``information.fit_prediction``). :mod:`~omnijax.design.validate` simulates the design with the closed-loop simulator
of :mod:`omnijax.synthetic`, fits the logs with ``omnijax.identify.fit`` and compares;
:mod:`~omnijax.design.output` writes the reference (CSV, MCAP), a plot and the report.
``omnijax design SPEC.toml`` does all of it (:mod:`~omnijax.design.spec` for the keys).
"""

from omnijax.design.information import Noise, Problem, Rates, make_problem, standard_errors
from omnijax.design.limits import Limits
from omnijax.design.optimize import Design, excitation
from omnijax.design.spec import DesignSpec, load_spec, parse_spec
from omnijax.design.trajectory import Basis, Trajectory, harmonics, states
from omnijax.design.validate import Validation, simulate, validate

__all__ = ["excitation", "from_spec", "Design", "DesignSpec", "load_spec", "parse_spec", "Problem", "make_problem",
           "Noise", "Rates", "standard_errors", "Limits", "Basis", "Trajectory", "harmonics", "states",
           "simulate", "validate", "Validation"]


def from_spec(spec: DesignSpec, *, progress=None, iterations: int | None = None) -> Design:
    """:func:`excitation` with a design spec's settings.

    Arguments:
        spec: a :class:`DesignSpec` (:func:`load_spec`).
        progress: optional callable progress(step, iterations, loss, criterion).
        iterations: overrides the spec's ``[optimizer] iterations``.
    """
    return excitation(spec.problem, spec.limits, spec.basis, criterion_kind=spec.criterion,
                      parameters=spec.parameters, iterations=iterations or spec.iterations,
                      learning_rate=spec.learning_rate, rate_hz=spec.rate_hz, seed=spec.seed, margin=spec.margin,
                      progress=progress)
