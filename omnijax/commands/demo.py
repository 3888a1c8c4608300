"""``omnijax demo``: simulate a four-wheel omni robot along a figure-eight and print what its wheels do.

A quick look at the model with no log needed: the inverse dynamics give the torques that drive
the path, the RK4 rollout driven by those torques retraces it, and the table shows wheel speeds
and torques at a few instants.
"""

from __future__ import annotations

import argparse
import json


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--wheels", type=int, default=4, help="number of wheels N >= 3 (default 4)")
    parser.add_argument("--duration", type=float, default=4.0, help="seconds to simulate (default 4)")
    parser.add_argument("--json", action="store_true", help="print the table as JSON")


def run(args: argparse.Namespace) -> int:
    import jax
    import jax.numpy as jnp

    import omnijax as oj
    from omnijax.errors import InputError

    if args.wheels < 3:
        raise InputError(f"--wheels: expected an integer >= 3, got {args.wheels}")
    if not args.duration > 0:
        raise InputError(f"--duration: expected seconds > 0, got {args.duration}")
    robot = oj.omni(args.wheels, 0.05, 0.2, 12.0, inertia=0.3, rolling_friction=1e-3, wheel_inertia=2e-4)
    dt = 0.002
    steps = int(round(args.duration / dt))

    def path(t):  # a figure-eight while turning
        return jnp.stack([0.5 * jnp.sin(t), 0.25 * jnp.sin(2 * t), 0.6 * jnp.sin(0.5 * t)], -1)

    times = dt * jnp.arange(steps)
    rate = jax.vmap(jax.jacfwd(path))
    accel = jax.vmap(jax.jacfwd(jax.jacfwd(path)))
    held = times + dt / 2  # torques held over each step, sampled at its middle
    torques = oj.wheel_torques(robot, path(held), rate(held), accel(held))
    poses, rates = oj.simulate(robot, path(0.0), rate(jnp.zeros(1))[0], torques, dt)
    speeds = oj.wheel_speeds_world(robot, poses, rates)
    drift = float(jnp.max(jnp.linalg.norm(poses[:, :2] - path(times)[:, :2], axis=-1)))

    rows = []
    for k in range(0, steps, max(1, steps // 8)):
        rows.append({"t_s": float(times[k]), "pose": [float(v) for v in poses[k]],
                     "wheel_speed_rad_s": [float(v) for v in speeds[k]],
                     "torque_nm": [float(v) for v in torques[k]]})
    if args.json:
        print(json.dumps({"wheels": args.wheels, "rows": rows, "max_drift_m": drift}, indent=2))
        return 0
    print(f"{args.wheels}-wheel omni robot (M = 12 kg, J = 0.3 kg m², r = 5 cm, R = 20 cm) on a figure-eight")
    header = "  t [s]   x [m]   y [m]  φ [rad] | " + " ".join(f"ω{i} [rad/s]" for i in range(args.wheels))
    print(header + " | " + " ".join(f"T{i} [N m]" for i in range(args.wheels)))
    for row in rows:
        print(f"{row['t_s']:7.2f} " + " ".join(f"{v:7.3f}" for v in row["pose"]) + " | "
              + " ".join(f"{v:11.3f}" for v in row["wheel_speed_rad_s"]) + " | "
              + " ".join(f"{v:9.4f}" for v in row["torque_nm"]))
    print(f"forward rollout driven by the inverse-dynamics torques stays within {drift * 1e3:.3f} mm of the path")
    return 0
