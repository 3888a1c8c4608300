"""Values no robot makes are left out before any fit; off-unit quaternions are normalised (real files)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from omnijax.errors import LogError, SpecError
from omnijax.logs import LogMapping, read_log, write_log
from omnijax.logs.outliers import spikes
from tests.logs_helpers import Ros2File, joint_msg, pose_msg

DATA = Path(__file__).resolve().parent.parent / "data"
SAMPLE = DATA / "omni3_short.mcap"
MAPPING = {"joint_topic": "/joint_states", "pose_topic": "/pose"}


@pytest.fixture(scope="module")
def clean():
    return read_log(SAMPLE, MAPPING)


def _spiked(tmp_path, clean, *, field=None, pose=None, row=700, column=1, value=None, scale=None):
    """The sample with one value replaced (or scaled), written to a real MCAP file and read back."""
    joints, track = clean.joints, clean.pose
    if field is not None:
        values = getattr(joints, field).copy()
        values[row, column] = value if value is not None else values[row, column] * scale
        joints = dataclasses.replace(joints, **{field: values})
    if pose is not None:
        values = track.pose.copy()
        values[row, column] += pose
        track = dataclasses.replace(track, pose=values)
    path = tmp_path / "spiked.mcap"
    write_log(path, dataclasses.replace(clean, joints=joints, pose=track))
    return path


def _outlier_notes(log):
    return [n for n in log.notes if "far outside" in n]


@pytest.mark.parametrize("field, value", [("velocity", 1e30), ("effort", 3e196), ("position", 1.98e279)])
def test_an_absurd_joint_value_is_left_out_with_a_note(tmp_path, clean, field, value):
    """One wheel speed of 1e30 gave a mass of 1e-26 kg: the message is dropped, and the note says so."""
    log = read_log(_spiked(tmp_path, clean, field=field, value=value), MAPPING)
    notes = _outlier_notes(log)
    assert len(notes) == 1 and field in notes[0] and "wheel_left" in notes[0] and "left out" in notes[0]
    assert len(log.joints.time) == len(clean.joints.time) - 1
    kept = np.delete(np.arange(len(clean.joints.time)), 700)
    np.testing.assert_array_equal(log.joints.time, clean.joints.time[kept])
    np.testing.assert_array_equal(getattr(log.joints, field), getattr(clean.joints, field)[kept])


def test_a_sign_flip_at_the_peak_speed_is_an_outlier(tmp_path, clean):
    """A flipped sign bit: off its neighbours by twice the peak speed, beyond anything the wheel does."""
    row = int(np.argmax(np.abs(clean.joints.velocity[:, 0])))
    log = read_log(_spiked(tmp_path, clean, field="velocity", row=row, column=0, scale=-1.0), MAPPING)
    assert len(_outlier_notes(log)) == 1 and len(log.joints.time) == len(clean.joints.time) - 1


def test_a_pose_that_jumps_for_one_frame_is_left_out(tmp_path, clean):
    log = read_log(_spiked(tmp_path, clean, pose=5.0, row=300, column=0), MAPPING)
    notes = _outlier_notes(log)
    assert len(notes) == 1 and "/pose" in notes[0] and "x (m)" in notes[0]
    assert len(log.pose.time) == len(clean.pose.time) - 1


def test_outliers_keep_and_refuse(tmp_path, clean):
    path = _spiked(tmp_path, clean, field="velocity", value=1e30)
    kept = read_log(path, dict(MAPPING, outliers="keep"))
    assert not _outlier_notes(kept) and kept.joints.velocity[700, 1] == 1e30
    with pytest.raises(LogError, match=r"velocity value.*wheel_left.*outliers = 'refuse'"):
        read_log(path, dict(MAPPING, outliers="refuse"))
    with pytest.raises(SpecError, match="outliers must be one of"):
        LogMapping(outliers="clip")


def test_the_shipped_samples_have_no_outliers():
    """No false alarm on real motion: fast turns, reversals, noise at every sample rate we ship."""
    for path in sorted(DATA.glob("*.mcap")):
        assert not _outlier_notes(read_log(path)), path


def test_spikes_keep_steps_ramps_and_short_transients():
    """The running median keeps a step, a ramp and a three-sample pulse; only a lone spike is flagged."""
    t = np.arange(400) * 0.01
    rng = np.random.default_rng(3)
    level = np.where(t > 2.0, 1.0, 0.0) + rng.normal(0, 1e-3, t.shape)  # a torque step
    level[100:103] += 0.8  # a genuine 3-sample pulse
    ramp = 3.0 * t + rng.normal(0, 1e-4, t.shape)  # an angle
    assert not spikes(level)[0].any()
    assert not spikes(ramp, "integrating")[0].any()
    level[300] = 40.0
    ramp[5] += 1.0
    assert np.flatnonzero(spikes(level)[0]).tolist() == [300]
    assert np.flatnonzero(spikes(ramp, "integrating")[0]).tolist() == [5]


def test_quaternions_off_unit_norm_are_normalised_with_a_note(tmp_path):
    """A norm of 1.004 (accepted before, yaw computed unnormalised, up to 8 mrad off) now reads exact."""
    path = tmp_path / "norms.mcap"
    f = Ros2File(path)
    yaws = np.linspace(-3.0, 3.0, 60)
    for k, yaw in enumerate(yaws):
        ns = 1_000_000 + 10_000_000 * k
        msg = pose_msg(ns, 0.01 * k, 0.0, yaw)
        q = msg["pose"]["orientation"]
        for key in q:
            q[key] *= 1.004
        f.write("/pose", "pose_stamped", msg, ns)
        f.write("/joint_states", "joint_state", joint_msg(ns, ["a"], [0.1 * k], [0.0], [0.0]), ns)
    f.close()
    log = read_log(path)
    np.testing.assert_allclose(log.pose.pose[:, 2], yaws, atol=1e-12)
    assert any("not unit quaternions" in n and "normalised" in n and "0.004" in n for n in log.notes)
