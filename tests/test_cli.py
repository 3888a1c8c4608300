"""The ``omnijax`` dispatcher and ``omnijax demo``."""

import contextlib
import io
import json
import subprocess
import sys

import pytest

from omnijax.cli import COMMANDS, main

# The demo's rollout is driven by torques held over 2 ms steps, sampled mid-step: RK4 and the
# hold leave a drift of O(dt²) per unit time, measured at 3 µm over 4 s.
DEMO_DRIFT_M = 1e-4


def run(*argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(list(argv))
        except SystemExit as exit_:  # argparse's own errors and --help
            code = exit_.code
    return code, out.getvalue(), err.getvalue()


def test_help_lists_every_command_without_importing_jax():
    code = ("import sys; from omnijax.cli import main\n"
            "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
            "print('jax' in sys.modules)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip().endswith("False")
    for name in COMMANDS:
        assert name in result.stdout


def test_the_console_script_flushes_and_keeps_the_exit_status():
    # entry() leaves with os._exit: what it printed must still arrive through a pipe, whole.
    def script(*argv):
        code = f"import sys; sys.argv = ['omnijax', *{list(argv)!r}]; from omnijax.cli import entry; entry()"
        return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)

    done = script("demo", "--json", "--wheels", "3", "--duration", "0.5")
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["wheels"] == 3  # the whole document: it parses
    usage = script("frobnicate")
    assert usage.returncode == 2 and "invalid choice" in usage.stderr


def test_unknown_command_and_missing_command_are_usage_errors():
    assert run("frobnicate")[0] == 2
    assert run()[0] == 2


def test_demo_prints_wheel_speeds_and_torques_and_retraces_its_path():
    code, stdout, _ = run("demo", "--json", "--wheels", "3", "--duration", "1.0")
    assert code == 0
    body = json.loads(stdout)
    assert body["wheels"] == 3 and len(body["rows"]) >= 8
    assert all(len(row["wheel_speed_rad_s"]) == 3 and len(row["torque_nm"]) == 3 for row in body["rows"])
    assert body["max_drift_m"] < DEMO_DRIFT_M
    code, stdout, _ = run("demo", "--duration", "0.2")
    assert code == 0 and "T3 [N m]" in stdout


@pytest.mark.parametrize("argv, word", [(("demo", "--wheels", "2"), "--wheels"),
                                        (("demo", "--duration", "0"), "--duration")])
def test_demo_bad_arguments_are_one_line_and_exit_2(argv, word):
    code, _, stderr = run(*argv)
    assert code == 2
    assert stderr.count("\n") == 1 and word in stderr
