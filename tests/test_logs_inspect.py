"""`omnijax inspect`: the channel table, the fit's choice, --json, bags (scan) and files (summary)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from omnijax.cli import main
from omnijax.logs import JointStates, Log, write_bag, write_log
from tests.logs_helpers import make_log


# Rates and gaps are ratios / differences of whole-ns log times in float64: rounding only.
FLOAT_RTOL = 1e-9


@pytest.fixture(scope="module")
def log():
    return make_log(joint_n=400, pose_n=80)


def run(capsys, *argv):
    capsys.readouterr()
    status = main(["inspect", *map(str, argv)])
    out = capsys.readouterr()
    return status, out.out, out.err


def test_table_lists_channels_and_the_fit_choice(tmp_path, capsys, log):
    path = write_log(tmp_path / "a.mcap", log, pose_type="odometry")
    status, out, err = run(capsys, path)
    assert status == 0 and err == ""
    lines = out.splitlines()
    assert "2 channels, 480 messages (summary section + scan)" in lines[0]
    row = next(line for line in lines if line.startswith("/joint_states"))
    # 400 messages 5 ms apart: 200 Hz over 1.995 s
    assert row.split()[1:7] == ["sensor_msgs/msg/JointState", "cdr", "400", "200.00", "1.995", "0.0050"]
    assert any(line.startswith("/odom") and "nav_msgs/msg/Odometry" in line for line in lines)
    assert "fit would use joints: /joint_states ['front_left', 'front_right', 'rear_left', 'rear_right']" in out
    assert "fit would use pose:   /odom odom -> base_link (80 samples" in out


def test_json_output(tmp_path, capsys, log):
    path = write_log(tmp_path / "a.mcap", log, encoding="json", pose_type="tf")
    status, out, _ = run(capsys, path, "--json")
    assert status == 0
    report = json.loads(out)
    assert report["source"] == "summary" and report["error"] is None
    by_topic = {c["topic"]: c for c in report["channels"]}
    js = by_topic["/joint_states"]
    assert js["messages"] == js["summary_messages"] == 400
    assert js["message_encoding"] == "json" and js["schema_encoding"] == "jsonschema" and js["kind"] == "joint_state"
    assert js["rate_hz"] == pytest.approx(200.0, rel=FLOAT_RTOL)
    assert js["max_gap_s"] == pytest.approx(0.005, rel=FLOAT_RTOL)
    assert by_topic["/tf"]["kind"] == "tf"
    assert report["fit"]["joints"]["names"] == list(log.joints.names)
    assert report["fit"]["pose"] == {"topic": "/tf", "frame_id": "odom", "child_frame_id": "base_link",
                                     "samples": 80, "start_s": log.pose.time[0], "end_s": log.pose.time[-1]}


def test_bag_is_scanned_and_gaps_counted(tmp_path, capsys, log):
    keep = np.r_[0:100, 250:400]  # a 0.755 s hole in the joint states
    j = log.joints
    holed = Log(JointStates(j.time[keep], j.position[keep], j.velocity[keep], j.effort[keep], j.names), log.pose)
    bag = write_bag(tmp_path / "bag", holed, splits=3)
    status, out, err = run(capsys, bag, "--json", "--max-gap", "1.0")
    report = json.loads(out)
    assert status == 0 and report["source"] == "scan" and len(report["files"]) == 3
    js = next(c for c in report["channels"] if c["topic"] == "/joint_states")
    assert js["messages"] == 250 and js["gaps_over_limit"] == 0
    assert js["max_gap_s"] == pytest.approx(0.755, rel=FLOAT_RTOL)
    status, out, err = run(capsys, bag, "--json")  # default limit 0.5 s: the fit would refuse it
    report = json.loads(out)
    assert status == 2 and "gap of 0.755 s" in report["error"] and "gap of 0.755 s" in err
    js = next(c for c in report["channels"] if c["topic"] == "/joint_states")
    assert js["gaps_over_limit"] == 1


def test_several_logs_are_inspected_each_with_its_own_outcome(tmp_path, capsys, log):
    """``omnijax inspect a.mcap b.mcap`` (as ``fit`` takes them; it was refused): each log its
    table, a broken one its own error line, the worst exit status; --json one object per line."""
    a = write_log(tmp_path / "a.mcap", log)
    b = write_log(tmp_path / "b.mcap", log, pose_type="odometry")
    broken = tmp_path / "broken.mcap"
    broken.write_text("not an MCAP file\n")
    status, out, err = run(capsys, a, broken, b)
    assert status == 2
    assert [line.split(":")[0] for line in out.splitlines() if line.endswith("(summary section + scan)")] == [
        str(a), str(b)]
    errors = [line for line in err.splitlines() if "error:" in line]
    assert len(errors) == 1 and str(broken) in errors[0]
    status, out, _ = run(capsys, a, b, "--json")
    assert status == 0
    assert [json.loads(line)["path"] for line in out.splitlines()] == [str(a), str(b)]
