"""Calibration of identification: coverage, bias and efficiency over many simulated logs.

Each *set* is many logs simulated by ``omnijax.synthetic.make_logs`` from one simulation spec,
**each log its own trajectory** (its own drive seed, so the spread of the estimates is that of
noise and design together, as a user's logs are) and its own noise, fitted by
``omnijax.identify.fit`` with the matching spec of ``fitting/``. For every free parameter:

- coverage: the fraction of logs whose 95 % interval — the fit's ``interval_95``, ± t_0.975(ν)
  standard errors with ν the standard error's own degrees of freedom, cut at a bound the
  estimate sits on — holds the truth (target 90–99 %); ``coverage_95_normal`` is that of ± 1.96
  standard errors, beside it, and ``median_dof`` the median ν;
- bias: |mean error| / mean standard error (target < 1/3);
- calibration: the standard deviation of the errors / their mean standard error (1 when the
  standard errors are true);
- efficiency: the mean standard error / the mean Cramér–Rao bound of the same logs (target
  ≤ 1.2). The bound of each log comes from its own noise-free signals at the true parameters:
  white Gaussian pose noise (σ_xy, σ_φ) on the pose samples, whose path is the odometry of the
  exact wheel angles with one unknown start pose for the whole log, and white torque noise σ_T
  on every wheel torque sample, whose mean is the model's inverse dynamics plus unknown
  internal (null-space) torques, projected out. Noise on the wheel angles and speeds is left
  out of the bound (it is small next to these), which makes it a slightly optimistic — still a
  lower — bound. It is independent of how the fit forms its residuals.

The sets:

- ``omni3``, ``omni4``, ``mecanum4``: the samples' robots and drives (``data/*.toml``), 30 s;
- ``zero_truth``: the omni3 robot with wheel spin inertia J_w = 0 and rolling friction η = 0
  (both free in the fit: they must be estimated at 0, not anchored), weakly excited: speeds
  and rates a quarter of the sample's, so many samples sit in the friction's smooth zone;
- ``speed_noise``: the omni3 robot with a friction width ε = 0.01 rad/s and wheel-speed noise
  0.05 rad/s, 5× ε (the errors-in-variables case of the friction's smooth sign);
- ``sensor_imu``: the omni3 robot (one radius) with a 200 Hz gyro (bias 0.01 rad/s) and no
  tracked pose: the radius from the IMU yaw stream, M, J, η, J_w from the torques;
- ``sensor_imu_accel``: ``sensor_imu`` with the IMU acceleration stream forced on
  (``[method] imu_acceleration = true``) beside the yaw stream;
- ``sensor_lidar_imu``: a lidar-like pose (10 Hz, 2 cm, 0.01 rad) and the gyro;
- ``effort_current``, ``effort_voltage``: the omni3 robot logging motor current (k_t 0.03
  N·m/A through 19.2:1 at 85 %) or motor voltage (and R 1.2 Ω, k_e 0.03 V·s/rad), fitted with
  the same [torque] constants;
- ``current_imu``, ``current_lidar_imu``, ``voltage_imu``, ``voltage_lidar_imu``: those
  efforts with the two motion references above (every effort × reference pair);
- ``geometry_free``, ``mecanum_geometry_free``: the omni3 and mecanum4 sets with the layout's
  length started 2 cm off and free (``wheel_distance`` 0.22 m for 0.20; ``half_width`` 0.17 m
  for 0.15, with ``half_length`` known: a 45° mecanum tells only their sum);
- ``current_motor_free``: ``effort_current`` with the torque constant started 17 % low
  (0.025 N·m/A) and free, the robot weighed (mass held at its truth: without an absolute
  scale the torque constant is not in the log);
- ``voltage_motor_free``: ``voltage_lidar_imu`` with the torque constant (0.025) and the
  back-EMF constant (0.025 V·s/rad) free, the robot weighed.

The Cramér–Rao bound models pose and wheel-torque noise only, so the sensor and effort sets get
none.

``--alternatives`` also fits every set with ``friction_speed = "measured"`` (the smooth sign on
the logged speeds instead of on differenced wheel angles). Results go to
``benchmarks/results/bench_identification.json``.

    python benchmarks/bench_identification.py            # 100 logs per set
    python benchmarks/bench_identification.py --quick    # 8 per set, a smoke run (≤ 2 min; to *_quick.json)
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import os
import platform
import sys
import time
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from omnijax import synthetic
from omnijax.cpu import cpu_info
from omnijax.dynamics import wheel_torques_body
from omnijax.identify import fit, load_spec, objective
from omnijax.identify.problem import build_problem
from omnijax.identify.report import truth_parameters
from omnijax.kinematics import body_twist
from omnijax.robot import effective_geometry, wrench_matrix

ROOT = Path(__file__).resolve().parent.parent
TARGET_COVERAGE = (0.90, 0.99)
TARGET_BIAS = 1.0 / 3.0
TARGET_EFFICIENCY = 1.2
# Issue 10's bars on every log's error, relative to the truth: the scale, inertia, radii and layout
# lengths within 1 %, friction, spin inertia and motor constants within 5 % (the worst of a set).
TARGET_WORST_ERROR = {"mass": 0.01, "inertia": 0.01, "wheel_radius": 0.01, "wheel_distance": 0.01, "half_width": 0.01,
                      "rolling_friction": 0.05, "wheel_inertia": 0.05, "torque_constant": 0.05, "back_emf": 0.05}
JUDGED = ("mass", "inertia", "wheel_radius", "rolling_friction", "wheel_inertia", "wheel_distance", "half_width",
          "torque_constant", "back_emf")


def _sample_spec(name: str) -> dict:
    with open(ROOT / "data" / f"{name}.toml", "rb") as handle:
        spec = tomllib.load(handle)
    spec.pop("log", None)
    spec.get("drive", {}).pop("seed", None)  # each log its own trajectory
    return spec


def sets(duration: float) -> dict:
    """{set name: (simulation spec, fit spec name, fit spec overrides)}."""
    out = {}
    for robot in ("omni3", "omni4", "mecanum4"):
        sim = _sample_spec(robot)
        sim["duration_s"] = duration
        out[robot] = (sim, robot, {})
    weak = _sample_spec("omni3")
    weak["duration_s"] = duration
    weak["robot"].update(wheel_inertia=0.0, rolling_friction=0.0)
    for key in ("max_speed_m_s", "max_rate_rad_s", "max_accel_m_s2", "max_angular_accel_rad_s2", "spin_rate_rad_s"):
        weak["drive"][key] *= 0.25
    out["zero_truth"] = (weak, "omni3", {})
    noisy = _sample_spec("omni3")
    noisy["duration_s"] = duration
    noisy["robot"]["friction_width"] = 0.01
    noisy["noise"]["wheel_speed_rad_s"] = 0.05
    out["speed_noise"] = (noisy, "omni3", {"robot": {"friction_width": 0.01}})
    # Sensor sets (issue 10): what robots without motion capture, or with motors, log:
    # effort (torque | current | voltage) x motion reference (mocap | IMU | lidar-like pose + IMU).
    motor = {"torque_constant": 0.03, "gear_ratio": 19.2, "efficiency": 0.85}
    efforts = {"torque": None, "current": motor, "voltage": dict(motor, resistance=1.2, back_emf=0.03)}
    for effort_name, constants in efforts.items():
        for motion in ("mocap", "imu", "lidar_imu"):
            if effort_name == "torque" and motion == "mocap":
                continue  # the default set
            sim = _sample_spec("omni3")
            sim["duration_s"] = duration
            overrides = {}
            if constants is not None:
                sim["effort"] = {"source": effort_name, **constants}
                overrides["torque"] = {"source": effort_name, **constants}
            if motion == "imu":
                sim["robot"]["wheel_radius"] = 0.0501  # one radius: a gyro tells the radii's scale, not their spread
                sim["imu"] = {"rate_hz": 200.0, "yaw_rate_bias_rad_s": 0.01}
                sim["log"] = {"write_pose": False}
                overrides["parameters"] = {"wheel_radius": {"per_wheel": False}, "time_offset": {"free": False}}
            elif motion == "lidar_imu":
                sim["rates"]["pose_hz"] = 10.0
                sim["noise"].update(pose_position_m=0.02, pose_angle_rad=0.01)
                sim["imu"] = {"rate_hz": 200.0, "yaw_rate_bias_rad_s": 0.01}
            name = f"effort_{effort_name}" if motion == "mocap" else (
                f"sensor_{motion}" if effort_name == "torque" else f"{effort_name}_{motion}")
            out[name] = (sim, "omni3", overrides)
    # the IMU-only set with the accelerometer's stream forced on as well as the gyro's
    imu_sim, imu_spec, imu_overrides = out["sensor_imu"]
    out["sensor_imu_accel"] = (copy.deepcopy(imu_sim), imu_spec,
                               dict(copy.deepcopy(imu_overrides), method={"imu_acceleration": True}))
    # Free geometry and motor constants, each started off its truth (issue 10).
    omni_sim, _, _ = out["omni3"]
    out["geometry_free"] = (copy.deepcopy(omni_sim), "omni3",
                            {"robot": {"wheel_distance": 0.22}, "parameters": {"wheel_distance": {"free": True}}})
    mecanum_sim, _, _ = out["mecanum4"]
    out["mecanum_geometry_free"] = (copy.deepcopy(mecanum_sim), "mecanum4",
                                    {"robot": {"half_width": 0.17}, "parameters": {"half_width": {"free": True}}})
    weighed = {"free": False}
    current_sim, _, current_overrides = out["effort_current"]
    out["current_motor_free"] = (copy.deepcopy(current_sim), "omni3", {
        "torque": dict(current_overrides["torque"], torque_constant=0.025),
        "robot": {"mass": current_sim["robot"]["mass"]},
        "parameters": {"torque_constant": {"free": True}, "mass": weighed}})
    voltage_sim, _, voltage_overrides = out["voltage_lidar_imu"]
    out["voltage_motor_free"] = (copy.deepcopy(voltage_sim), "omni3", {
        "torque": dict(voltage_overrides["torque"], torque_constant=0.025, back_emf=0.025),
        "robot": {"mass": voltage_sim["robot"]["mass"]},
        "parameters": {"torque_constant": {"free": True}, "back_emf": {"free": True}, "mass": weighed}})
    return out


def fit_spec(name: str, overrides: dict):
    """The spec fitting/<name>.toml with ``overrides`` {table: {key: value}} merged in (a
    [parameters] override merges into each parameter's own table)."""
    raw = tomllib.load(open(ROOT / "fitting" / f"{name}.toml", "rb"))
    raw["truth"] = None
    for table, values in overrides.items():
        if table == "parameters":
            for key, value in values.items():
                raw.setdefault("parameters", {}).setdefault(key, {}).update(value)
        else:
            raw.setdefault(table, {}).update(values)
    return load_spec(raw)


def true_value(truth: dict, name: str) -> float:
    base = name.split("[")[0]
    if base == "time_offset":
        return truth["clock_offset_s"]
    if base not in truth["robot"]:  # layout lengths, motor and sensor constants: as the report reads them
        flat = truth_parameters(truth)
        per_wheel = [v for k, v in flat.items() if k.startswith(base + "[")]
        value = flat.get(name, float(np.mean(per_wheel)) if per_wheel and "[" not in name else None)
        if value is None:
            raise KeyError(f"no truth for {name}")
        return float(value)
    value = truth["robot"][base]
    if isinstance(value, list):
        return value[int(name.split("[")[1].rstrip("]"))] if "[" in name else float(np.mean(value))
    return float(value)


def cramer_rao(sim: dict, seed: int, spec) -> dict:
    """Cramér–Rao standard errors {parameter: σ} of one log's design (see the module docstring)."""
    clean = copy.deepcopy(sim)
    noise = dict(sim["noise"])
    clean["noise"] = {k: (0 if k == "encoder_counts_per_rev" else 0.0) for k in noise}
    (log, truth), = synthetic.make_logs(clean, [seed])
    with jax.enable_x64(True):
        whole = dataclasses.replace(spec, method=dataclasses.replace(spec.method, kinematic_window=0.0,
                                                                     offset_search=0.0))
        whole = dataclasses.replace(whole, parameters=dict(whole.parameters, time_offset=dataclasses.replace(
            whole.parameters["time_offset"], initial=truth["clock_offset_s"])))
        prepared = build_problem(log, whole)
        problem = prepared.problem
        layout = problem.config.layout
        values = np.array([true_value(truth, n) for n in layout.scalar_names()])
        x = jnp.asarray(layout.to_internal(values))
        sigma = {"position": np.float64(noise["pose_position_m"]), "heading": np.float64(noise["pose_angle_rad"]),
                 "estimate": np.array([False, False])}
        problem = problem.replace(streams={"kinematic": problem.streams["kinematic"]}, noise={"kinematic": sigma},
                                  config=dataclasses.replace(problem.config, streams=("kinematic",)))
        _, h, _, _ = jax.jit(objective.linearize)(problem, x, {"kinematic": jnp.asarray(True)})
        info = np.asarray(h)
        # Torque part, per sample: the wrench-space projection (internal torques are unknown).
        speed = np.asarray(log.joints.velocity)
        accel = np.gradient(speed, np.asarray(log.joints.time), axis=0)

        def torques(x):
            robot = objective.point_at(problem, x).robot
            return wheel_torques_body(robot, body_twist(robot, jnp.asarray(speed)), body_twist(robot, jnp.asarray(accel)))

        jt = np.asarray(jax.jit(jax.jacfwd(torques))(x))  # (T, N, P)
        robot = objective.point_at(problem, x).robot
        a = np.asarray(wrench_matrix(robot))
        rho = np.asarray(effective_geometry(robot)[1])
        null = np.linalg.svd(a)[2][3:].T
        proj = np.eye(len(rho))
        if null.size:
            q, _ = np.linalg.qr(np.diag(rho) @ null)
            proj = proj - q @ q.T
        info = info + np.einsum("tnp,nm,tmq->pq", jt, proj, jt) / noise["effort_nm"] ** 2
    idx = np.nonzero(problem.free)[0]
    cov = np.linalg.pinv(info[np.ix_(idx, idx)])
    derivative = np.asarray(layout.derivative(x))[idx]
    names = layout.scalar_names()
    return {names[i]: float(math.sqrt(max(cov[j, j], 0.0)) * derivative[j]) for j, i in enumerate(idx)}


def _interval_holds(value, se, truth, bound, interval=None) -> bool:
    """Whether the 95 % interval holds the truth: the fit's own (Student's t with the standard
    error's degrees of freedom) where given, else ±1.96 s.e.; one on a lower bound reaches down to it."""
    lo, hi = interval if interval is not None else (value - 1.96 * se, value + 1.96 * se)
    if bound == "lower":
        lo = min(lo, value)
    return lo <= truth <= hi


def run_set(name: str, sim: dict, spec, n_logs: int, first_seed: int, crb_logs: int) -> dict:
    t0 = time.perf_counter()
    seeds = list(range(first_seed, first_seed + n_logs))
    logs = synthetic.make_logs(sim, seeds)
    t_sim = time.perf_counter() - t0
    rows, times, failures = {}, [], []
    for (log, truth), seed in zip(logs, seeds):
        t1 = time.perf_counter()
        result = fit(log, spec)
        times.append(time.perf_counter() - t1)
        if not result.converged:
            failures.append(f"seed {seed}: {result.message}")
        for p in result.parameters:
            if p.free:
                rows.setdefault(p.name, []).append((p.value, p.standard_error, true_value(truth, p.name), p.bound,
                                                    p.identifiable, p.interval_95, p.degrees_of_freedom))
    t2 = time.perf_counter()
    # The bound models pose and wheel-torque noise; a set with other sensors (or no pose) gets none.
    plain = "imu" not in sim and sim.get("log", {}).get("write_pose", True) and "effort" not in sim
    bounds = [cramer_rao(sim, seed, spec) for seed in seeds[:crb_logs]] if plain else []
    t_crb = time.perf_counter() - t2
    table = {}
    for pname, values in rows.items():
        value = np.array([v[0] for v in values])
        se = np.array([np.nan if v[1] is None else v[1] for v in values])
        truth = np.array([v[2] for v in values])
        ok = np.isfinite(se)
        err = value - truth
        held = [_interval_holds(v, s, t, b, i) for v, s, t, b, _, i, _ in values if s is not None]
        held_normal = [_interval_holds(v, s, t, b) for v, s, t, b, *_ in values if s is not None]
        dofs = [nu for *_, nu in values if nu is not None]
        entry = {
            "logs": len(values), "identified": int(ok.sum()), "truth_mean": float(np.mean(truth)),
            "coverage_95": float(np.mean(held)) if held else None,
            "coverage_95_normal": float(np.mean(held_normal)) if held_normal else None,
            "median_dof": float(np.median(dofs)) if dofs else None,
            "mean_error": float(np.mean(err[ok])) if ok.any() else None,
            "bias_over_se": float(abs(np.mean(err[ok])) / np.mean(se[ok])) if ok.any() else None,
            "sd_over_se": float(np.std(err[ok], ddof=1) / np.mean(se[ok])) if ok.sum() > 1 else None,
            "mean_se": float(np.mean(se[ok])) if ok.any() else None,
            "at_bound": int(sum(1 for v in values if v[3] is not None)),
            "max_relative_error": float(np.max(np.abs(err[ok] / truth[ok]))) if ok.any() and np.all(truth[ok] != 0) else None,
        }
        crb = [b[pname] for b in bounds if pname in b]
        if crb and ok[: len(crb)].all():
            entry["cramer_rao_se"] = float(np.mean(crb))
            entry["se_over_crb"] = float(np.mean(se[: len(crb)]) / np.mean(crb))
        table[pname] = entry
    return {"parameters": table, "failures": failures,
            "timing": {"simulate_s": t_sim, "fit_s_mean": float(np.mean(times)), "fit_s_first": float(times[0]),
                       "cramer_rao_s": t_crb}}


def verdict(entry: dict, name: str) -> list[str]:
    base = name.split("[")[0]
    if base not in JUDGED:
        return []
    problems = []
    cov = entry["coverage_95"]
    if cov is None or not TARGET_COVERAGE[0] <= cov <= TARGET_COVERAGE[1]:
        problems.append(f"coverage {cov}")
    if entry["bias_over_se"] is None or entry["bias_over_se"] >= TARGET_BIAS:
        problems.append(f"bias {entry['bias_over_se']:.2f} SE" if entry["bias_over_se"] is not None else "no SE")
    if entry.get("se_over_crb") is not None and entry["se_over_crb"] > TARGET_EFFICIENCY:
        problems.append(f"SE {entry['se_over_crb']:.2f}x CRB")
    worst, bar = entry.get("max_relative_error"), TARGET_WORST_ERROR.get(base)
    if worst is not None and bar is not None and worst > bar:
        problems.append(f"worst error {100 * worst:.2f} % > {100 * bar:g} %")
    return problems


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="8 logs per set, 10 s each (a smoke run, ≤ 2 min; to bench_identification_quick.json)")
    parser.add_argument("--logs", type=int, default=None, help="logs per set (default 100)")
    parser.add_argument("--duration", type=float, default=None, help="s per simulated log (default 30)")
    parser.add_argument("--sets", default=None, help="comma-separated set names (default: all)")
    parser.add_argument("--crb-logs", type=int, default=20, help="logs per set whose Cramér–Rao bound is computed")
    parser.add_argument("--alternatives", action="store_true", help="also friction_speed = 'measured'")
    parser.add_argument("--first-seed", type=int, default=1000,
                        help="the first set's first log seed (each later set starts 1000 further on)")
    parser.add_argument("--kinematic-window", type=float, default=None,
                        help="s, the fit spec's [method] kinematic_window (default: the spec's; long logs)")
    parser.add_argument("--method", action="append", default=[], metavar="KEY=VALUE",
                        help="a [method] setting of every set's fit spec, e.g. dynamic_window=0.6 (repeatable; "
                             "the value read as TOML)")
    parser.add_argument("--out", default=None, help="the JSON to write (default results/bench_identification.json, "
                        "--quick: results/bench_identification_quick.json)")
    args = parser.parse_args(argv)
    method_overrides = {}
    for item in args.method:
        key, sep, value = item.partition("=")
        if not sep:
            parser.error(f"--method: expected KEY=VALUE, got {item!r}")
        method_overrides[key.strip()] = tomllib.loads(f"v = {value.strip()}")["v"]
    args.out = args.out or str(ROOT / "benchmarks" / "results" / f"bench_identification{'_quick' if args.quick else ''}.json")
    n_logs = args.logs or (8 if args.quick else 100)
    duration = args.duration or (10.0 if args.quick else 30.0)
    crb_logs = min(args.crb_logs, n_logs, 1 if args.quick else args.crb_logs)  # quick: the bound once per set (its compile is most of it)
    started = time.perf_counter()
    chosen = sets(duration)
    if args.sets:
        chosen = {k: v for k, v in chosen.items() if k in args.sets.split(",")}
    results = {
        "benchmark": "bench_identification",
        "machine": {"platform": platform.platform(), "processor": platform.processor(), "python": platform.python_version(),
                    "cpu_count": os.cpu_count(), "jax": jax.__version__, "devices": [str(d) for d in jax.devices()],
                    "load_average_1min": os.getloadavg()[0], "cpu_detected": cpu_info().as_dict()},
        "settings": {"logs_per_set": n_logs, "duration_s": duration, "cramer_rao_logs": crb_logs,
                     "first_seed": args.first_seed,
                     "kinematic_window": args.kinematic_window, "method": method_overrides,
                     "targets": {"coverage_95": TARGET_COVERAGE, "bias_over_se_below": TARGET_BIAS,
                                 "se_over_crb_at_most": TARGET_EFFICIENCY,
                                 "worst_relative_error_at_most": TARGET_WORST_ERROR}},
        "sets": {},
    }
    failures = []
    variants = [("default", {})]
    if args.alternatives:
        variants.append(("measured_friction_speed", {"method": {"friction_speed": "measured"}}))
    for index, (set_name, (sim, spec_name, overrides)) in enumerate(chosen.items()):
        for label, extra in variants:
            merged = copy.deepcopy(overrides)
            if args.kinematic_window is not None:
                merged.setdefault("method", {})["kinematic_window"] = args.kinematic_window
            merged.setdefault("method", {}).update(method_overrides)
            for table, values in extra.items():
                merged.setdefault(table, {}).update(values)
            spec = fit_spec(spec_name, merged)
            t0 = time.perf_counter()
            out = run_set(set_name, sim, spec, n_logs, args.first_seed + 1000 * index,
                          crb_logs if label == "default" else 0)
            key = f"{set_name}/{label}"
            results["sets"][key] = out
            print(f"{key}: {n_logs} logs in {time.perf_counter() - t0:.1f} s"
                  f"{'; not converged: ' + '; '.join(out['failures']) if out['failures'] else ''}", file=sys.stderr)
            print(f"  {'parameter':18s} {'cover95':>7s} {'±1.96':>6s} {'dof':>7s} {'bias/SE':>7s} {'sd/SE':>6s} "
                  f"{'SE/CRB':>6s} {'bound':>5s} {'worst %':>7s}",
                  file=sys.stderr)
            for pname, e in out["parameters"].items():
                bad = verdict(e, pname) if label == "default" else []
                if bad:
                    failures.append(f"{key} {pname}: " + ", ".join(bad))

                def f(v):
                    return float("nan") if v is None else v
                print(f"  {pname:18s} {f(e['coverage_95']):7.2f} {f(e['coverage_95_normal']):6.2f} "
                      f"{f(e['median_dof']):7.3g} {f(e['bias_over_se']):7.2f} {f(e['sd_over_se']):6.2f} "
                      f"{f(e.get('se_over_crb')):6.2f} {e['at_bound']:5d} {100 * f(e.get('max_relative_error')):7.2f}"
                      f"{'  <- ' + ', '.join(bad) if bad else ''}",
                      file=sys.stderr)
            failures.extend(f"{key}: not converged: {m}" for m in out["failures"])
    results["failures"] = failures
    results["total_s"] = time.perf_counter() - started
    if args.out != "-":
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(results, indent=2))
    print(json.dumps({"failures": failures, "total_s": results["total_s"], "out": args.out}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
