"""`omnijax fit`: exit codes, report.json contents, plots, the printed table, warnings, progress.

The CLI runs in-process (``omnijax.cli.main``) so the fit compiles once for the module; the
fits run on the short sample ``data/omni3_short.mcap`` and on a pure-translation log of the
same length written here with ``omnijax.logs.write_log``. Bad inputs are real files: a
missing path, a text file named .mcap, a spec with an unknown key, a spec for 4 wheels.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from omnijax.cli import main
from omnijax.commands import fit as fit_command

ROOT = Path(__file__).resolve().parent.parent
SHORT_LOG = ROOT / "data" / "omni3_short.mcap"
SHORT_SPEC = ROOT / "fitting" / "omni3_short.toml"
SHORT_TRUTH = ROOT / "data" / "omni3_short.truth.json"
FOUR_WHEEL_LOG = ROOT / "data" / "omni4.mcap"

needs_sample = pytest.mark.skipif(
    not (SHORT_LOG.is_file() and SHORT_SPEC.is_file() and SHORT_TRUTH.is_file()),
    reason="the short sample data/omni3_short.mcap and fitting/omni3_short.toml are not there",
)

# The SI unit of each parameter, from docs/model.md's conventions (written apart from the code).
EXPECTED_UNITS = {"mass": "kg", "inertia": "kg·m²", "wheel_radius": "m", "rolling_friction": "m",
                  "wheel_inertia": "kg·m²", "viscous_friction": "N·m·s/rad", "friction_width": "rad/s",
                  "time_offset": "s"}
# An estimate is "within tolerance of truth" inside 4 standard errors (a 4σ miss happens by
# chance once in ~16 000 parameters, so a failure means a bias or an overconfident error)...
TRUTH_SIGMAS = 4.0
# ... and, for the parameters issue 4 names, within the acceptance's relative error on the
# full samples, loosened 2x for the short sample (a third of the data: √3 larger errors).
TRUTH_RELATIVE = {"mass": 0.02, "inertia": 0.02, "wheel_radius": 0.02, "rolling_friction": 0.10}
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
MIN_PNG_BYTES = 5_000  # an empty 1-axis Agg figure is already ~10 kB: smaller means nothing drawn


def run_cli(*argv: str) -> tuple[int, str, str]:
    """(exit status, stdout, stderr) of ``omnijax`` with ``argv``, in this process."""
    out, err = io.StringIO(), io.StringIO()
    # No persistent compilation cache: it is a process-wide JAX setting, and the other test
    # modules of this process must run as they would alone.
    argv = list(argv) + (["--no-compile-cache"] if argv and argv[0] == "fit" else [])
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue(), err.getvalue()


def base_name(name: str) -> str:
    return name.split("[", 1)[0]


def true_value(truth_file: dict, name: str) -> float:
    """The truth of scalar parameter ``name`` from a synthetic truth.json (its "robot" table)."""
    base = base_name(name)
    if base == "time_offset":
        return truth_file["clock_offset_s"]  # joint clock minus pose clock, the fit's sign
    value = truth_file["robot"][base]
    if isinstance(value, list):
        if "[" in name:
            return value[int(name.split("[")[1].rstrip("]"))]
        assert len(set(value)) == 1, (name, value)  # a shared parameter has one true value
        return value[0]
    return value


# ---------------------------------------------------------------------------------------------
# Bad input: one line on stderr, exit status 2
# ---------------------------------------------------------------------------------------------

def assert_one_line_error(code: int, stderr: str, *words: str) -> None:
    assert code == 2, stderr
    lines = [line for line in stderr.splitlines() if line.strip()]
    errors = [line for line in lines if "error:" in line]
    assert len(errors) == 1, stderr
    assert "Traceback" not in stderr
    for word in words:
        assert word in errors[0], (word, errors[0])


def test_missing_log_is_exit_2(tmp_path):
    missing = tmp_path / "nowhere.mcap"
    code, _, err = run_cli("fit", str(missing), "--spec", str(SHORT_SPEC), "--out", str(tmp_path / "o"))
    assert_one_line_error(code, err, "nowhere.mcap")


def test_missing_spec_is_exit_2(tmp_path):
    log = tmp_path / "x.mcap"
    log.write_bytes(b"")
    code, _, err = run_cli("fit", str(log), "--spec", str(tmp_path / "nospec.toml"))
    assert_one_line_error(code, err, "nospec.toml")


def test_no_spec_found_is_exit_2(tmp_path):
    log = tmp_path / "unknown_robot_xyz.mcap"
    log.write_bytes(b"")
    code, _, err = run_cli("fit", str(log), "--out", str(tmp_path / "o"))
    assert_one_line_error(code, err, "no fit spec", "unknown_robot_xyz.toml")


@needs_sample
def test_non_mcap_file_is_exit_2(tmp_path):
    log = tmp_path / "notes.mcap"
    log.write_text("this is a text file, not an MCAP log\n" * 20)
    code, _, err = run_cli("fit", str(log), "--spec", str(SHORT_SPEC), "--out", str(tmp_path / "o"))
    assert_one_line_error(code, err, "notes.mcap")
    assert not (tmp_path / "o" / "report.json").exists()


@needs_sample
def test_truncated_mcap_is_exit_2_or_reported(tmp_path):
    """A log cut after its first 300 bytes keeps no intact message: exit 2, naming the file."""
    log = tmp_path / "cut.mcap"
    log.write_bytes(SHORT_LOG.read_bytes()[:300])
    code, _, err = run_cli("fit", str(log), "--spec", str(SHORT_SPEC), "--out", str(tmp_path / "o"))
    assert_one_line_error(code, err, "cut.mcap")


@needs_sample
def test_bad_spec_key_is_exit_2(tmp_path):
    spec = tmp_path / "bad.toml"
    spec.write_text(SHORT_SPEC.read_text() + "\n[bogus_table_xyz]\nspeed = 3\n")
    code, _, err = run_cli("fit", str(SHORT_LOG), "--spec", str(spec), "--out", str(tmp_path / "o"))
    assert_one_line_error(code, err, "bogus_table_xyz")


@needs_sample
@pytest.mark.skipif(not FOUR_WHEEL_LOG.is_file(), reason="data/omni4.mcap is not there")
def test_spec_for_wrong_wheel_count_is_exit_2(tmp_path):
    """A 4-wheel log with a 3-wheel spec is refused before any fitting, whether the spec names
    its 3 joints (the reader cannot find them) or leaves the reader to pick the joints."""
    code, _, err = run_cli("fit", str(FOUR_WHEEL_LOG), "--spec", str(SHORT_SPEC), "--out", str(tmp_path / "o"))
    assert_one_line_error(code, err, "omni4.mcap", "wheel_front")
    unnamed = tmp_path / "three_wheels.toml"
    unnamed.write_text("\n".join(line for line in SHORT_SPEC.read_text().splitlines()
                                 if not line.startswith("joint_names")) + "\n")
    code, _, err = run_cli("fit", str(FOUR_WHEEL_LOG), "--spec", str(unnamed), "--out", str(tmp_path / "o"))
    assert_one_line_error(code, err, "omni4.mcap", "4 wheel joints", "3 wheels")
    assert not (tmp_path / "o" / "report.json").exists()


# ---------------------------------------------------------------------------------------------
# A good fit: report.json, plots, the table
# ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def short_fit(tmp_path_factory):
    if not (SHORT_LOG.is_file() and SHORT_SPEC.is_file()):
        pytest.skip("short sample not there")
    out = tmp_path_factory.mktemp("fit") / "short"
    code, stdout, stderr = run_cli("fit", str(SHORT_LOG), "--spec", str(SHORT_SPEC), "--out", str(out))
    return code, stdout, stderr, out


@needs_sample
def test_fit_exit_0_and_report_keys(short_fit):
    code, _, stderr, out = short_fit
    assert code == 0, stderr
    report = json.loads((out / "report.json").read_text())
    for key in ("schema", "omnijax_version", "log", "spec", "timings", "parameters", "free_names",
                "covariance", "correlation", "covariance_method", "residuals", "identifiability",
                "converged", "iterations", "cost", "message", "method", "validation", "warnings", "plots"):
        assert key in report, key
    from omnijax import __version__

    assert report["omnijax_version"] == __version__
    assert Path(report["log"]["path"]).name == SHORT_LOG.name
    assert Path(report["spec"]["path"]).name == SHORT_SPEC.name
    assert isinstance(report["spec"]["settings"], dict) and "log" in report["spec"]["settings"]
    assert report["converged"] is True
    for stage in ("import_s", "read_s", "fit_total_s", "plots_s", "report_s", "command_s"):
        assert report["timings"][stage] >= 0.0, stage
    n_free = len(report["free_names"])
    assert np.asarray(report["covariance"]).shape == (n_free, n_free)


@needs_sample
def test_report_units_and_values_near_truth(short_fit):
    _, _, _, out = short_fit
    report = json.loads((out / "report.json").read_text())
    truth_file = json.loads(SHORT_TRUTH.read_text())
    names = set()
    for p in report["parameters"]:
        base = base_name(p["name"])
        names.add(base)
        assert p["unit"] == EXPECTED_UNITS[base], p
        if not p["free"]:
            assert p["value"] == pytest.approx(p["initial"], rel=0, abs=0), p  # fixed stays fixed
            continue
        t = true_value(truth_file, p["name"])
        assert p["truth"] == pytest.approx(t, rel=1e-12)
        assert p["identifiable"], p
        assert p["standard_error"] > 0, p
        assert abs(p["value"] - t) <= TRUTH_SIGMAS * p["standard_error"], p
        if base in TRUTH_RELATIVE:
            assert abs(p["value"] - t) <= TRUTH_RELATIVE[base] * abs(t), p
        assert p["error_percent"] == pytest.approx(100 * (p["value"] - t) / t, rel=1e-9)
    assert {"mass", "inertia", "wheel_radius", "rolling_friction"} <= names


@needs_sample
def test_plots_written_and_not_empty(short_fit):
    _, _, _, out = short_fit
    report = json.loads((out / "report.json").read_text())
    assert {"wheel_speeds.png", "torques.png", "residuals.png", "validation.png"} <= set(report["plots"])
    from matplotlib.image import imread

    for name in report["plots"]:
        data = (out / name).read_bytes()
        assert data[:8] == PNG_MAGIC, name
        assert len(data) > MIN_PNG_BYTES, name
        image = imread(out / name)
        assert image.shape[0] > 200 and image.shape[1] > 200, name
        # not a blank canvas: a drawn figure has many distinct colours
        assert np.unique(image.reshape(-1, image.shape[-1])[::7], axis=0).shape[0] > 20, name


def test_plot_warm_up_writes_nothing_and_selects_no_pyplot_backend(tmp_path):
    # omnijax fit runs it in a thread beside the fit: it must leave no file and no global backend
    # (a fresh interpreter: other modules of this test process may have imported pyplot)
    code = ("import sys; from omnijax.identify.plots import warm_up; warm_up(); "
            "assert 'matplotlib.pyplot' not in sys.modules, 'pyplot imported'")
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert list(tmp_path.iterdir()) == []


@needs_sample
def test_table_lists_every_parameter(short_fit):
    _, stdout, _, out = short_fit
    report = json.loads((out / "report.json").read_text())
    lines = stdout.splitlines()
    for p in report["parameters"]:
        rows = [line for line in lines if line.split() and line.split()[0] == p["name"]]
        assert len(rows) == 1, (p["name"], stdout)
        row = rows[0]
        assert p["unit"] in row, row
        if p["free"] and p["identifiable"]:
            assert "±" in row, row
            assert "%" not in row  # the error column is a number; the % is in the header
            error = float(row.split()[row.split().index(p["unit"]) + 2])
            assert error == pytest.approx(p["error_percent"], abs=0.006), row
        elif not p["free"]:
            assert "fixed" in row, row
    assert "truth" in stdout and "error %" in stdout


@needs_sample
def test_progress_line_per_stage_when_not_a_tty(short_fit):
    _, _, stderr, _ = short_fit
    stages = [line for line in stderr.splitlines() if line.startswith("omnijax fit [")]
    assert any("reading log" in s for s in stages), stderr
    assert any("writing report" in s for s in stages), stderr
    assert "\r" not in stderr  # no in-place redraws into a pipe or file


@needs_sample
def test_json_output_is_the_report(tmp_path):
    code, stdout, stderr = run_cli("fit", str(SHORT_LOG), "--spec", str(SHORT_SPEC), "--out", str(tmp_path),
                                   "--json", "--quiet", "--no-plots")
    assert code == 0, stderr
    body = json.loads(stdout)
    on_disk = json.loads((tmp_path / "report.json").read_text())
    assert body["parameters"] == on_disk["parameters"]
    assert body["plots"] == [] and not list(tmp_path.glob("*.png"))
    assert "omnijax fit [" not in stderr  # --quiet: no progress


@needs_sample
def test_no_convergence_is_exit_1_with_the_report_written(tmp_path):
    """One iteration per solve cannot converge: exit 1, said on stderr, the report still written."""
    spec = tmp_path / "one_iteration.toml"
    text = SHORT_SPEC.read_text().replace("[method]", "[method]\nmax_iterations = 1", 1)
    text = re.sub(r'^truth = .*$', f'truth = "{SHORT_TRUTH.as_posix()}"', text, flags=re.M)
    spec.write_text(text)
    code, stdout, stderr = run_cli("fit", str(SHORT_LOG), "--spec", str(spec), "--out", str(tmp_path / "o"),
                                   "--no-plots", "--quiet")
    assert code == 1, stderr
    assert "did not converge" in stderr and "NOT CONVERGED" in stdout
    assert json.loads((tmp_path / "o" / "report.json").read_text())["converged"] is False


@needs_sample
def test_several_logs_one_report_each_and_the_worst_status(tmp_path):
    """Two logs: the good one is fitted and reported, the bad one gets its error line; exit 2."""
    bad = tmp_path / "elsewhere" / SHORT_LOG.name  # same stem as the good log, another folder
    bad.parent.mkdir()
    bad.write_text("not an MCAP file\n")
    code, stdout, stderr = run_cli("fit", str(SHORT_LOG), str(bad), "--spec", str(SHORT_SPEC), "--out", str(tmp_path / "o"),
                                   "--json", "--quiet", "--no-plots")
    assert code == 2
    bodies = [json.loads(line) for line in stdout.splitlines()]
    assert len(bodies) == 1 and Path(bodies[0]["log"]["path"]) == SHORT_LOG
    stem = SHORT_LOG.name.removesuffix(".mcap")
    assert (tmp_path / "o" / stem / "report.json").is_file()
    assert not (tmp_path / "o" / f"{stem}-2" / "report.json").exists()
    errors = [line for line in stderr.splitlines() if "error:" in line]
    assert len(errors) == 1 and str(bad) in errors[0]


@needs_sample
@pytest.mark.parametrize("mode", ["together", "sequential"])
def test_each_logs_failure_is_its_own(tmp_path, mode):
    """A log at rest (exit 2) and one whose cost overflows (exit 3) get their own lines; the good
    log is still fitted and reported. Once, an effort of 3e196 took every log of the batch down."""
    import dataclasses

    from omnijax.logs import read_log, write_log

    spec = tmp_path / "keep.toml"  # the effort of 3e196 kept past the reader's outlier screen
    text = SHORT_SPEC.read_text().replace("[log]", '[log]\noutliers = "keep"', 1)
    spec.write_text(re.sub(r"(?m)^truth = .*$", f"truth = {json.dumps(str(SHORT_TRUTH))}", text))
    log = read_log(SHORT_LOG)
    j = log.joints
    still = dataclasses.replace(j, position=np.zeros_like(j.position), velocity=np.zeros_like(j.velocity))
    effort = j.effort.copy()
    effort[700, 1] = 3e196
    rest = write_log(tmp_path / "rest.mcap", dataclasses.replace(log, joints=still))
    overflow = write_log(tmp_path / "overflow.mcap", dataclasses.replace(log, joints=dataclasses.replace(j, effort=effort)))
    extra = ["--sequential"] if mode == "sequential" else []
    code, stdout, stderr = run_cli("fit", str(rest), str(SHORT_LOG), str(overflow), "--spec", str(spec),
                                   "--out", str(tmp_path / "o"), "--json", "--quiet", "--no-plots", *extra)
    assert code == 3, stderr
    bodies = [json.loads(line) for line in stdout.splitlines()]
    assert [Path(b["log"]["path"]) for b in bodies] == [SHORT_LOG]
    errors = [line for line in stderr.splitlines() if "error:" in line]
    assert len(errors) == 2, stderr
    assert str(rest) in errors[0] and "the wheels do not turn" in errors[0]
    assert str(overflow) in errors[1] and "failed in its dynamic stage" in errors[1] and "overflow" in errors[1]
    assert not (tmp_path / "o" / "overflow").exists() and not (tmp_path / "o" / "rest").exists()


@needs_sample
def test_strict_makes_a_warning_exit_3_with_the_report_written(tmp_path):
    """--strict for CI: wheel spin inertia held at 0 on a robot that has it is named by the
    fixed-value check, and the run fails instead of exiting 0."""
    text = re.sub(r"(?m)^wheel_inertia = .*$", "wheel_inertia = 0.0", SHORT_SPEC.read_text())
    text = text.replace("[parameters.wheel_inertia]\nfree = true", "[parameters.wheel_inertia]\nfree = false")
    assert "[parameters.wheel_inertia]\nfree = false" in text
    spec = tmp_path / "no_spin.toml"
    spec.write_text(re.sub(r"(?m)^truth = .*$", f"truth = {json.dumps(str(SHORT_TRUTH))}", text))
    code, stdout, stderr = run_cli("fit", str(SHORT_LOG), "--spec", str(spec), "--out", str(tmp_path / "o"),
                                   "--no-plots", "--quiet", "--strict")
    assert code == 3, stderr
    assert "--strict" in stderr and "wheel_inertia is fixed at 0" in stderr
    report = json.loads((tmp_path / "o" / "report.json").read_text())
    assert any(a["check"] == "fixed_pull" and a["subject"] == "wheel_inertia" and not a["passed"]
               for a in report["adequacy"])


def test_several_logs_are_fitted_together_as_they_are_one_by_one(tmp_path):
    """``omnijax fit A B`` (omnijax.identify.fit_many) reports what ``--sequential`` reports: in this
    process, one CPU device, fit_many fits one by one; a fresh process splits the CPU into two
    devices and fits the logs as one batch."""
    other = tmp_path / "copy" / SHORT_LOG.name
    other.parent.mkdir()
    other.write_bytes(SHORT_LOG.read_bytes())
    reports = {}
    for mode in ("together", "sequential"):
        extra = ["--sequential"] if mode == "sequential" else []
        code, stdout, _ = run_cli("fit", str(SHORT_LOG), str(other), "--spec", str(SHORT_SPEC),
                                  "--out", str(tmp_path / mode), "--json", "--quiet", "--no-plots", *extra)
        assert code == 0
        reports[mode] = [json.loads(line) for line in stdout.splitlines()]
    assert len(reports["together"]) == 2
    assert reports["together"][0]["timings"]["batch_size"] == 2
    # The batch: a fresh process (this one has started JAX) split into two devices.
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="")
    done = subprocess.run([sys.executable, "-m", "omnijax.cli", "fit", str(SHORT_LOG), str(other), "--spec",
                           str(SHORT_SPEC), "--out", str(tmp_path / "split"), "--json", "--no-plots",
                           "--no-compile-cache", "--cpu-devices", "2"],
                          env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "fitting 2 logs together on 2 device(s)" in done.stderr
    reports["batched"] = [json.loads(line) for line in done.stdout.splitlines()]
    for mode in ("together", "batched"):
        for mine, sequential in zip(reports[mode], reports["sequential"], strict=True):
            assert mine["log"]["path"] == sequential["log"]["path"]
            for a, b in zip(mine["parameters"], sequential["parameters"], strict=True):
                assert a["name"] == b["name"]
                if a["value"] is not None:
                    # fit_many's documented agreement with fit: 1e-5 standard errors (tests/test_fleet.py)
                    np.testing.assert_allclose(a["value"], b["value"], rtol=1e-6, err_msg=(mode, a["name"]))


def test_report_json_is_strict_json(short_fit):
    _, _, _, out = short_fit

    def refuse(constant):
        raise AssertionError(f"report.json holds {constant}, which strict JSON readers reject")

    json.loads((out / "report.json").read_text(), parse_constant=refuse)


def test_truth_file_errors_name_the_file(tmp_path):
    from omnijax.errors import InputError
    from omnijax.identify.report import load_truth

    broken = tmp_path / "broken.truth.json"
    broken.write_text("{not json")
    with pytest.raises(InputError, match="broken.truth.json.*not JSON"):
        load_truth(broken)
    with pytest.raises(InputError, match="missing.truth.json"):
        load_truth(tmp_path / "missing.truth.json")
    odd = tmp_path / "odd.truth.json"
    odd.write_text(json.dumps({"robot": {"mass": 3.0, "wheel_radius": [0.1, 0.2]}, "clock_offset_s": -0.01}))
    assert load_truth(odd) == {"mass": 3.0, "wheel_radius[0]": 0.1, "wheel_radius[1]": 0.2, "time_offset": -0.01}


def test_a_parsed_truth_gives_what_its_file_gives(tmp_path):
    # the benchmarks read simulated truths in memory: the same names and values as the file
    from omnijax.errors import InputError
    from omnijax.identify.report import load_truth, truth_parameters

    body = {"robot": {"mass": 3.0, "wheel_position": [[0.2, 0.0], [-0.1, 0.1], [-0.1, -0.1]]},
            "effort": {"source": "current", "torque_constant": 0.03}, "clock_offset_s": 0.004}
    path = tmp_path / "parsed.truth.json"
    path.write_text(json.dumps(body))
    flat = truth_parameters(body)
    assert flat == load_truth(path)
    assert flat["torque_constant"] == 0.03 and flat["time_offset"] == 0.004
    np.testing.assert_allclose(flat["wheel_distance[0]"], 0.2)
    with pytest.raises(InputError, match=r"in memory: expected an object with a \"parameters\""):
        truth_parameters([1.0], "in memory")


# ---------------------------------------------------------------------------------------------
# A pure-translation log: J is reported unidentifiable, with no number
# ---------------------------------------------------------------------------------------------

def translation_log(path: Path) -> None:
    """The short sample's simulation re-run with the rotation switched off, written to ``path``.

    Same robot, noise, rates and duration as data/omni3_short.mcap (from its truth.json's
    "spec"), so the fit sees the same shapes and reuses the module's compilation.
    """
    from omnijax import synthetic
    from omnijax.logs import write_log

    spec = json.loads(SHORT_TRUTH.read_text())["spec"]
    # synthetic's switches for no rotation: no heading oscillation, no steady spin
    spec["drive"] = dict(spec["drive"], amplitude_rad=0.0, spin_rate_rad_s=0.0)
    log, _ = synthetic.make_log(spec)
    assert np.ptp(log.pose.pose[:, 2]) < 0.05  # heading noise only: no rotation to learn J from
    write_log(path, log)


@needs_sample
def test_pure_translation_warns_inertia_unidentifiable(tmp_path):
    log = tmp_path / "translation.mcap"
    translation_log(log)
    code, stdout, stderr = run_cli("fit", str(log), "--spec", str(SHORT_SPEC), "--out", str(tmp_path / "o"),
                                   "--no-plots")
    assert code in (0, 1), stderr
    report = json.loads((tmp_path / "o" / "report.json").read_text())
    by_name = {p["name"]: p for p in report["parameters"]}
    inertia = by_name["inertia"]
    assert inertia["identifiable"] is False and inertia["value"] is None and inertia["standard_error"] is None
    # J itself named (not only wheel_inertia, whose name contains the word)
    yaw_words = [w for w in report["warnings"] if re.search(r"(?<![\w])(inertia|J)\b(?!\[)", w.replace("wheel_inertia", ""))]
    assert yaw_words, report["warnings"]
    assert "warnings:" in stdout and yaw_words[0] in stdout.split("warnings:")[1]
    row = next(line for line in stdout.splitlines() if line.split() and line.split()[0] == "inertia")
    assert "NOT IDENTIFIABLE" in row and "±" not in row
    # Translation alone still pins the wheel radii (odometry against the tracked pose): the
    # diagnosis must be about J, not give up on everything.
    for i in range(3):
        radius = by_name[f"wheel_radius[{i}]"]
        assert radius["identifiable"] is True and radius["standard_error"] > 0, radius


# ---------------------------------------------------------------------------------------------
# The text report on a real result, with its diagnostics changed
# ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def short_result():
    if not (SHORT_LOG.is_file() and SHORT_SPEC.is_file()):
        pytest.skip("short sample not there")
    from omnijax.identify import fit, load_spec
    from omnijax.logs import read_log

    spec = load_spec(SHORT_SPEC)
    return fit(read_log(SHORT_LOG, spec.mapping), spec)  # same shapes as the CLI's fit: no recompile


def test_unidentifiable_parameter_prints_no_number(short_result):
    import dataclasses

    from omnijax.identify.report import format_table

    params = tuple(dataclasses.replace(p, identifiable=False, standard_error=None) if p.name == "inertia" else p
                   for p in short_result.parameters)
    text = format_table(dataclasses.replace(short_result, parameters=params))
    row = next(line for line in text.splitlines() if line.split()[0] == "inertia")
    assert "NOT IDENTIFIABLE" in row
    assert f"{short_result.estimate('inertia'):.3f}"[:4] not in row  # no digits of the held value


def test_unconstrained_direction_is_worded_unless_a_warning_names_it(short_result):
    import dataclasses

    from omnijax.identify.report import format_warnings

    direction = {"eigenvalue": 1e-9, "direction": {"inertia": 0.95, "mass": -0.3}}

    def warnings(texts):
        ident = dataclasses.replace(short_result.identifiability, unidentified=(direction,), warnings=texts)
        return format_warnings(dataclasses.replace(short_result, identifiability=ident))

    assert warnings(("inertia: no rotation",)) == ["inertia: no rotation"]
    worded = warnings(("wheel_inertia: something else",))  # names wheel_inertia, not inertia
    assert len(worded) == 2 and "+0.95·inertia" in worded[1] and "-0.30·mass" in worded[1]


# ---------------------------------------------------------------------------------------------
# Pieces without a fit
# ---------------------------------------------------------------------------------------------

class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_progress_redraws_one_line_on_a_tty():
    stream = _Terminal()
    progress = fit_command.Progress(stream, tick=False)
    progress.stage("reading log")
    progress("kinematic", 1, 50, 12.5)
    progress.note("note: something the reader chose")
    progress("dynamic", 3, None, 1.25)
    progress.finish("done")
    text = stream.getvalue()
    assert "\n" not in text.split("note:")[0]  # stages before the note redraw one line in place
    assert text.count("\r") >= 3
    assert "kinematic  iteration 1/50  cost 12.5" in text
    assert "dynamic  iteration 3  cost 1.25" in text
    assert text.endswith("\n") and text.rstrip().endswith("done")  # padded over the longer line
    assert set(progress.stages) == {"reading log", "kinematic", "dynamic"}


def test_progress_ticks_through_a_silent_stage_on_a_tty(monkeypatch):
    monkeypatch.setattr(fit_command, "TICK_S", 0.05)  # the ticker's period, shortened for the test
    stream = _Terminal()
    progress = fit_command.Progress(stream)
    progress.stage("compiling")
    deadline = time.monotonic() + 5.0  # generous: a loaded CI machine may schedule the ticker late
    while stream.getvalue().count("compiling") < 3 and time.monotonic() < deadline:
        time.sleep(0.01)
    progress.abort()
    text = stream.getvalue()
    assert text.count("compiling") >= 3  # the first draw and at least two ticks
    assert text.endswith("\r") and "\n" not in text  # the line is cleared for what follows


def test_progress_prints_a_line_per_stage_elsewhere():
    stream = io.StringIO()
    progress = fit_command.Progress(stream)
    for step in range(5):
        progress("kinematic", step + 1, 5, 10.0 - step)
    progress("dynamic", 1, 5, 1.0)
    progress.finish("done")
    lines = stream.getvalue().splitlines()
    assert len(lines) == 3 and "kinematic" in lines[0] and "dynamic" in lines[1] and "done" in lines[2]


def test_spec_search_order(tmp_path):
    log = tmp_path / "data" / "robot7.mcap"
    log.parent.mkdir()
    log.write_bytes(b"")
    with pytest.raises(Exception, match="no fit spec"):
        fit_command.find_spec(log, cwd=tmp_path)
    simulation = log.with_suffix(".toml")
    simulation.write_text("[drive]\namplitude_m = 0.5\n")  # how data/ keeps a sample's simulation spec
    with pytest.raises(Exception, match="no fit spec"):
        fit_command.find_spec(log, cwd=tmp_path)
    simulation.write_text("[method]\nmax_iterations = 3\n")
    assert fit_command.find_spec(log, cwd=tmp_path) == simulation
    beside = tmp_path / "data" / "robot7.fit.toml"
    beside.write_text("")
    assert fit_command.find_spec(log, cwd=tmp_path) == beside
    in_fitting = tmp_path / "fitting" / "robot7.toml"
    in_fitting.parent.mkdir()
    in_fitting.write_text("")
    assert fit_command.find_spec(log, cwd=tmp_path / "elsewhere") == in_fitting


def test_compile_cache_folder(monkeypatch, tmp_path):
    monkeypatch.setenv("OMNIJAX_CACHE_DIR", str(tmp_path / "c"))
    assert fit_command.compile_cache_dir() == tmp_path / "c" / "jax"
    monkeypatch.delenv("OMNIJAX_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "x"))
    assert fit_command.compile_cache_dir() == tmp_path / "x" / "omnijax" / "jax"


def test_default_sample_found_from_any_directory(tmp_path):
    if not ((ROOT / "data" / "omni3.mcap").is_file() and (ROOT / "fitting" / "omni3.toml").is_file()):
        pytest.skip("the default sample is not there")
    log, spec = fit_command.find_sample(cwd=tmp_path)
    assert log.resolve() == (ROOT / "data" / "omni3.mcap").resolve()
    assert spec.resolve() == (ROOT / "fitting" / "omni3.toml").resolve()


# ---------------------------------------------------------------------------------------------
# --export
# ---------------------------------------------------------------------------------------------

def test_unknown_export_format_is_exit_2_before_reading(tmp_path):
    code, _, err = run_cli("fit", str(SHORT_LOG), "--spec", str(SHORT_SPEC), "--out", str(tmp_path / "o"),
                           "--export", "urdf,ros2")
    assert_one_line_error(code, err, "--export", "ros2_control, urdf, sysid", "'ros2'")
    assert not (tmp_path / "o").exists()


@needs_sample
def test_export_writes_the_three_files_and_the_folder_stays_ours(tmp_path):
    from omnijax.commands.fit import check_out_dir

    out = tmp_path / "o"
    code, stdout, stderr = run_cli("fit", str(SHORT_LOG), "--spec", str(SHORT_SPEC), "--out", str(out),
                                   "--no-plots", "--export", "ros2_control", "--export", "urdf,sysid")
    assert code == 0, stderr
    report = json.loads((out / "report.json").read_text())
    assert report["exports"] == ["ros2_control.yaml", "inertial.urdf", "sysid.json"]
    assert "export: " in stdout
    # omni3's wheels roll anticlockwise for a positive speed; omni_wheel_drive_controller's clockwise
    assert any(w.startswith("--export ros2_control: joint(s)") for w in report["warnings"])
    yaml = (out / "ros2_control.yaml").read_text()
    radii = [p["value"] for p in report["parameters"] if p["name"].startswith("wheel_radius")]
    assert f"wheel_radius: {float(np.mean(radii))!r}" in yaml
    gains = json.loads((out / "sysid.json").read_text())
    mass = next(p["value"] for p in report["parameters"] if p["name"] == "mass")
    assert "<mass value=\"" + repr(mass) + "\"/>" in (out / "inertial.urdf").read_text()
    assert gains["effort_unit"] == "N·m" and len(gains["axes"]["x"]["kA"]["standard_error"]) == 3
    assert check_out_dir(out) == "output"  # a rerun may replace it
