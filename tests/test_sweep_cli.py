"""``omnijax sweep``: exit codes, the table, sweep.json and sweep.png, and bad specs (exit 2)."""

import json

import numpy as np
import pytest

from omnijax.cli import main
from omnijax.errors import SpecError
from omnijax.sweep.spec import build_robots, grid, load_spec

SPEC = """
[robots]
layout = ["omni", "mecanum"]
n_wheels = [3, 4]
wheel_radius = {min = 0.04, max = 0.06, num = 2}
wheel_distance = 0.2
half_length = 0.2
half_width = 0.15
mass = 10.0
rolling_friction = 0.002

[trajectories]
duration = 1.0
rate = 50.0
[[trajectories.sines]]
count = 3
amplitude = [0.5, 0.5, 0.5]
frequency = [0.2, 0.8]
[[trajectories.circles]]
count = 1
radius = 1.0
speed = 0.5

[limits]
max_torque = 0.5

[sweep]
metric = "rms_torque"
top = 3
"""


def _write(tmp_path, text, name="spec.toml"):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def test_sweep_writes_table_json_and_plot(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["sweep", _write(tmp_path, SPEC), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    document = json.loads((out / "sweep.json").read_text())
    assert (out / "sweep.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # 2 radii × 2 wheel counts (omni) + 2 radii (mecanum)
    assert document["n_layouts"] == 6 and document["n_trajectories"] == 4
    assert document["samples_per_trajectory"] == 51
    values = np.array([layout["rms_torque"] for layout in document["layouts"]])
    met = np.array([layout["meets_limits"] for layout in document["layouts"]])
    # The ranking: layouts that meet the limits first, each group by increasing rms_torque.
    expected = np.lexsort((values, ~met))[:3]
    assert document["best"] == expected.tolist()
    assert "rms_torque" in printed and printed.count("\n") >= 5
    first_row = printed.splitlines()[2].split()
    assert first_row[0] == "1" and first_row[1] == document["layouts"][expected[0]]["layout"]


def test_sweep_json_flag_prints_json(tmp_path, capsys):
    assert main(["sweep", _write(tmp_path, SPEC), "--out", str(tmp_path / "o"), "--json", "--no-plot",
                 "--metric", "peak_wheel_speed"]) == 0
    document = json.loads(capsys.readouterr().out)
    assert document["metric"] == "peak_wheel_speed"
    assert not (tmp_path / "o" / "sweep.png").exists()


def test_cpu_devices_shard_the_command_and_keep_its_results(tmp_path, capsys):
    import os
    import subprocess
    import sys

    spec = _write(tmp_path, SPEC)
    assert main(["sweep", spec, "--out", str(tmp_path / "one"), "--json", "--no-plot"]) == 0
    here = json.loads(capsys.readouterr().out)
    # A fresh process: the split must come before JAX starts (this test process has started it).
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="")
    done = subprocess.run([sys.executable, "-m", "omnijax.cli", "sweep", spec, "--out", str(tmp_path / "two"),
                           "--json", "--no-plot", "--cpu-devices", "3"], env=env, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "on 3 device(s)" in done.stderr
    split = json.loads(done.stdout)
    assert split["devices"] == 3 and here["devices"] == 1
    assert split["best"] == here["best"]
    for name in split["units"]:
        np.testing.assert_allclose([layout[name] for layout in split["layouts"]],
                                   [layout[name] for layout in here["layouts"]], rtol=1e-5, err_msg=name)


def test_cpu_devices_must_be_a_positive_integer(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["sweep", _write(tmp_path, SPEC), "--cpu-devices", "0"])
    assert exit_info.value.code == 2
    assert "argument --cpu-devices: expected an integer >= 1, got '0'" in capsys.readouterr().err


@pytest.mark.parametrize(
    "change, key",
    [
        (("mass = 10.0", "mass = 10.0\nwheel_count = 4"), "robots.wheel_count"),
        (("[limits]", "[limitz]"), "[limitz]"),
        (("max_torque = 0.5", "max_torque = -0.5"), "limits.max_torque"),
        (("count = 3", "count = 3\nwiggle = 2"), "trajectories.sines[0].wiggle"),
        (('metric = "rms_torque"', 'metric = "torque"'), "sweep.metric"),
        (('layout = ["omni", "mecanum"]', 'layout = "omni"'), "robots.half_length"),
        (('layout = ["omni", "mecanum"]', 'layout = ["omni", "seed"]'), "robots.layout"),
        (('layout = ["omni", "mecanum"]', 'layout = ["omni", "mecanum"]\nbuilder = "omni"'), "robots.builder"),
        (("mass = 10.0", "mass = [10.0, -1.0]"), "robots.mass: expected a number > 0, got -1.0"),
        (("num = 2}", "num = 2, step = 1}"), "robots.wheel_radius.step"),
        (("n_wheels = [3, 4]", "n_wheels = [2, 4]"), "robots.n_wheels"),
    ],
)
def test_bad_spec_keys_exit_2_naming_the_key(tmp_path, capsys, change, key):
    text = SPEC.replace(*change, 1)
    assert text != SPEC
    assert main(["sweep", _write(tmp_path, text), "--out", str(tmp_path / "o")]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and key in error[0] and error[0].startswith("omnijax sweep: error:")
    with pytest.raises(SpecError, match=key.replace("[", r"\[").replace("]", r"\]")):
        load_spec(tmp_path / "spec.toml")


def test_missing_and_broken_files_exit_2(tmp_path, capsys):
    assert main(["sweep", str(tmp_path / "nope.toml")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert main(["sweep", _write(tmp_path, "[robots\nmass = 1")]) == 2
    assert "not valid TOML" in capsys.readouterr().err


def test_grid_is_the_product_per_layout(tmp_path):
    spec = load_spec(_write(tmp_path, SPEC))
    layouts = grid(spec)
    assert sum(layout["layout"] == "omni" for layout in layouts) == 4
    assert {layout["wheel_radius"] for layout in layouts} == {0.04, 0.06}
    _, robots = build_robots(spec)
    assert [r.n_wheels for r in robots] == [3, 3, 4, 4, 4, 4]


def test_deprecated_builder_key_gives_a_note_and_the_same_grid(tmp_path):
    old = _write(tmp_path, SPEC.replace("layout = ", "builder = ", 1), "old.toml")
    notes = []
    spec = load_spec(old, notes=notes)
    assert notes == [f'sweep spec {old}: robots.builder is deprecated: write layout = ["omni", "mecanum"]']
    assert grid(spec) == grid(load_spec(_write(tmp_path, SPEC), notes=notes)) and len(notes) == 1
    assert grid(spec)[0]["layout"] == "omni" and "builder" not in grid(spec)[0]
    with pytest.warns(FutureWarning, match="robots.builder is deprecated"):
        load_spec(old)


def test_rank_deficient_layout_names_its_values(tmp_path):
    # Mecanum rollers at δ = 0 all push along X_l: no lateral force, rank 2. Each value alone
    # is fine, so the spec loads; building the grid finds the layout and names its values.
    text = SPEC.replace('layout = ["omni", "mecanum"]', 'layout = "mecanum"').replace(
        "n_wheels = [3, 4]\n", "").replace("wheel_distance = 0.2\n", "").replace(
        "rolling_friction = 0.002", "roller_angle = [0.0, 0.7853981633974483]")
    spec = load_spec(_write(tmp_path, text))
    with pytest.raises(SpecError) as info:
        build_robots(spec)
    message = str(info.value)
    assert message.startswith(f"sweep spec {spec.source}: robots.layout: Robot: the wheel layout's wrench matrix "
                              "has rank 2"), message
    assert "'roller_angle': 0.0" in message and "'wheel_radius': 0.04" in message
