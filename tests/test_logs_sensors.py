"""IMU and twist streams in MCAP logs: write, read (columnar and through mcap-ros2-support), select, refuse.

Every file here is real: written by omnijax's writer, by mcap-ros2-support's own writer, or
by mcap's plain writer with hand-made payloads, then read back with :func:`read_log`.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2._dynamic import serialize_dynamic

from omnijax.cli import main
from omnijax.errors import InputError, LogError
from omnijax.logs import ImuTrack, PoseTrack, TwistTrack, read_log, write_log
from omnijax.logs import cdr, msgdefs
from tests.logs_helpers import NS, Ros2File, make_log, raw_file, stamp

# A quaternion made from sin/cos of a yaw has a norm within a few ulp of 1; the reader divides
# by it, takes atan2 and unwraps: the yaw (up to 4π here, ulp 1.8e-15) comes back within a few ulp.
QUAT_ATOL = 1e-14
SMALL_CHUNKS = 4000  # bytes: dozens of chunks, so a cut file keeps some and loses some


def _quat(yaw):
    yaw = np.asarray(yaw, float)
    return np.stack([np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2), np.cos(yaw / 2)], axis=-1)


def _imu(n=900, seed=1, t0=0.0025, dt=0.002, orientation=True) -> ImuTrack:
    """A random IMU track on whole-ns times inside make_log's joint span, with unmeasured rows."""
    rng = np.random.default_rng(seed)
    gyro = rng.normal(0, 0.5, (n, 3))
    accel = rng.normal(0, 1.0, (n, 3)) + [0.0, 0.0, 9.81]
    accel[5:9] = np.nan  # "not measured" for a few messages (covariance[0] = -1)
    quat = None
    if orientation:
        quat = _quat(np.cumsum(rng.uniform(0.0, 0.02, n)) + 3.0)  # crosses +π
        quat[100:110] = np.nan
    t = np.rint((t0 + dt * np.arange(n)) * 1e9) / 1e9
    return ImuTrack(t, gyro, accel, quat, frame_id="imu_link")


def _twist(n=390, seed=2, t0=0.004, dt=0.005, frame="base_link") -> TwistTrack:
    rng = np.random.default_rng(seed)
    t = np.rint((t0 + dt * np.arange(n)) * 1e9) / 1e9
    return TwistTrack(t, rng.normal(0, 0.3, (n, 3)), frame_id=frame)


@pytest.fixture(scope="module")
def base():
    return make_log(joint_n=400, pose_n=80)


@pytest.fixture(scope="module")
def full(base):
    """Joints, a mocap pose, an IMU, a TwistStamped and a wheel odometry (pose + twist) as extras."""
    t = base.joints.time
    rng = np.random.default_rng(3)
    odom = PoseTrack(t, np.cumsum(rng.normal(0, 0.01, (len(t), 3)), axis=0), "/wheel_odom", "odom", "base_link")
    odom_twist = TwistTrack(t, rng.normal(0, 0.2, (len(t), 3)), "/wheel_odom", "base_link")
    return dataclasses.replace(base, imu=_imu(), twist=_twist(), extras=(odom, odom_twist))


def _assert_imu(got: ImuTrack, want: ImuTrack):
    np.testing.assert_array_equal(got.time, want.time)
    np.testing.assert_array_equal(got.angular_velocity, want.angular_velocity)
    np.testing.assert_array_equal(got.linear_acceleration, want.linear_acceleration)
    if want.orientation is None:
        assert got.orientation is None
    else:
        np.testing.assert_array_equal(np.isnan(got.orientation), np.isnan(want.orientation))
        np.testing.assert_allclose(got.yaw, want.yaw, rtol=0, atol=QUAT_ATOL)


# ------------------------------------------------------------------------------ round trips

@pytest.mark.parametrize("encoding", ["ros2", "json"])
def test_imu_twist_and_odometry_round_trip(tmp_path, full, encoding):
    path = write_log(tmp_path / "s.mcap", full, encoding=encoding)
    got = read_log(path, pose_topic="/pose", twist_topic="/twist")
    _assert_imu(got.imu, full.imu)
    assert (got.imu.topic, got.imu.frame_id) == ("/imu/data", "imu_link")
    np.testing.assert_array_equal(got.twist.time, full.twist.time)
    np.testing.assert_array_equal(got.twist.twist, full.twist.twist)
    assert (got.twist.topic, got.twist.frame_id) == ("/twist", "base_link")
    assert any("using IMU channel /imu/data (the only sensor_msgs/msg/Imu channel)" in n for n in got.notes)
    # the extras' Odometry serves as pose and as twist at once
    odom, odom_twist = full.extras
    both = read_log(path, pose_topic="/wheel_odom", twist_topic="/wheel_odom")
    np.testing.assert_allclose(both.pose.pose, odom.pose, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(both.twist.twist, odom_twist.twist)
    assert both.pose.frame_id == "odom" and both.twist.frame_id == "base_link"
    # with two twist sources and none named, none is read, and the note says how to choose
    auto = read_log(path, pose_topic="/pose")
    assert auto.twist is None
    assert any("several twist sources" in n and "name one as twist_topic" in n for n in auto.notes)


def test_columnar_equals_mcap_ros2_support(tmp_path):
    """Imu, TwistStamped and Odometry messages encoded by mcap-ros2-support, read both ways."""
    rng = np.random.default_rng(4)
    path = tmp_path / "lib.mcap"
    f = Ros2File(path, chunk_size=SMALL_CHUNKS)
    n = 300
    gyro, accel, twist = rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), rng.normal(size=(n, 6))
    yaw = np.linspace(-3.0, 3.0, n)
    for k in range(n):
        ns = NS + k * 5_000_000
        cov = [-1.0 if k % 50 == 7 else 0.01] + [0.0] * 8
        f.write("/imu", "imu", {
            "header": {"stamp": stamp(ns), "frame_id": "imu"},
            "orientation": dict(zip("xyzw", _quat(yaw[k]).tolist())), "orientation_covariance": cov,
            "angular_velocity": dict(zip("xyz", gyro[k].tolist())), "angular_velocity_covariance": [0.0] * 9,
            "linear_acceleration": dict(zip("xyz", accel[k].tolist())), "linear_acceleration_covariance": [0.0] * 9},
            ns)
        f.write("/cmd", "twist_stamped", {"header": {"stamp": stamp(ns), "frame_id": "base_link"},
                                          "twist": {"linear": dict(zip("xyz", twist[k, :3].tolist())),
                                                    "angular": dict(zip("xyz", twist[k, 3:].tolist()))}}, ns)
        f.write("/odom", "odometry", {
            "header": {"stamp": stamp(ns), "frame_id": "odom"}, "child_frame_id": "base_link",
            "pose": {"pose": {"position": {"x": 0.1 * k, "y": 0.0, "z": 0.0},
                              "orientation": dict(zip("xyzw", _quat(yaw[k]).tolist()))}, "covariance": [0.0] * 36},
            "twist": {"twist": {"linear": dict(zip("xyz", twist[k, :3].tolist())),
                                "angular": dict(zip("xyz", twist[k, 3:].tolist()))}, "covariance": [0.0] * 36}}, ns)
    f.close()
    reads = {}
    for columnar in (True, False):
        for topic in ("/cmd", "/odom"):
            reads[columnar, topic] = read_log(path, pose_topic="/odom", imu_topic="/imu", twist_topic=topic,
                                              columnar=columnar)
    fast, slow = reads[True, "/cmd"], reads[False, "/cmd"]
    _assert_imu(fast.imu, slow.imu)
    known = np.arange(n) % 50 != 7
    np.testing.assert_array_equal(np.isnan(fast.imu.orientation).any(axis=1), ~known)
    np.testing.assert_allclose(fast.imu.yaw[known], np.unwrap(yaw)[known], rtol=0, atol=1e-14)
    np.testing.assert_array_equal(fast.imu.angular_velocity, gyro)
    np.testing.assert_array_equal(fast.imu.linear_acceleration, accel)
    for topic in ("/cmd", "/odom"):
        np.testing.assert_array_equal(reads[True, topic].twist.twist, twist[:, [0, 1, 5]])
        np.testing.assert_array_equal(reads[False, topic].twist.twist, twist[:, [0, 1, 5]])


def test_cdr_layouts_are_the_library_encoding():
    rng = np.random.default_rng(5)
    vals = rng.normal(size=(6, 13))
    for kind, layout, fields, msg in [
        ("imu", cdr.imu_layout("imu_link"),
         {"stamp.sec": [3] * 6, "stamp.nanosec": [7] * 6, "orientation": vals[:, :4], "angular_velocity": vals[:, 4:7],
          "linear_acceleration": vals[:, 7:10], "orientation_covariance": np.tile(vals[:, 10:11], 9),
          "angular_velocity_covariance": np.zeros((6, 9)), "linear_acceleration_covariance": np.full((6, 9), -1.0)},
         lambda i: {"header": {"stamp": {"sec": 3, "nanosec": 7}, "frame_id": "imu_link"},
                    "orientation": dict(zip("xyzw", vals[i, :4].tolist())),
                    "orientation_covariance": [float(vals[i, 10])] * 9,
                    "angular_velocity": dict(zip("xyz", vals[i, 4:7].tolist())), "angular_velocity_covariance": [0.0] * 9,
                    "linear_acceleration": dict(zip("xyz", vals[i, 7:10].tolist())),
                    "linear_acceleration_covariance": [-1.0] * 9}),
        ("twist_stamped", cdr.twist_stamped_layout("base_link"),
         {"stamp.sec": [1] * 6, "stamp.nanosec": [2] * 6, "twist": vals[:, :6]},
         lambda i: {"header": {"stamp": {"sec": 1, "nanosec": 2}, "frame_id": "base_link"},
                    "twist": {"linear": dict(zip("xyz", vals[i, :3].tolist())),
                              "angular": dict(zip("xyz", vals[i, 3:6].tolist()))}}),
    ]:
        name = msgdefs.ros2_schema_name(kind)
        encode = serialize_dynamic(name, msgdefs.ros2_schema_text(kind))[name]
        rows = cdr.encode_rows(layout, fields)
        for i in range(6):
            assert rows[i].tobytes() == encode(msg(i)), kind


def test_json_odometry_without_twist_is_a_pose_only(tmp_path, base):
    """A hand-written JSON Odometry with no twist field: read as a pose, never as a (zero) twist."""
    msgs = []
    for k, (t, row) in enumerate(zip(base.pose.time, base.pose.pose)):
        ns = int(round(t * 1e9))
        msgs.append((ns, json.dumps({"header": {"stamp": stamp(ns), "frame_id": "map"}, "child_frame_id": "base_link",
                                     "pose": {"pose": {"position": {"x": row[0], "y": row[1], "z": 0.0},
                                                       "orientation": dict(zip("xyzw", _quat(row[2]).tolist()))},
                                              "covariance": [0.0] * 36}}).encode()))
    path = tmp_path / "j.mcap"
    raw_file(path, [("/odom", "nav_msgs/msg/Odometry", "jsonschema", b"", "json", msgs)])
    got = read_log(path)
    np.testing.assert_allclose(got.pose.pose, base.pose.pose, rtol=0, atol=1e-12)
    assert got.twist is None
    with pytest.raises(LogError, match=r"channel /odom at stamp .*: non-finite twist"):
        read_log(path, twist_topic="/odom")


def test_writer_odometry_pose_alone_is_not_a_twist(tmp_path, base):
    """The writer's pose-only Odometry has a zero twist: auto-selection skips it; named, it is read with a note."""
    path = write_log(tmp_path / "o.mcap", base, pose_type="odometry")
    assert read_log(path).twist is None
    named = read_log(path, twist_topic="/odom")
    assert not named.twist.twist.any()
    assert any("its twist is zero or absent in every message" in n for n in named.notes)


def test_imu_yaw_is_unwrapped_and_nan_where_unknown():
    imu = _imu(n=400)
    yaw = imu.yaw
    known = np.isfinite(yaw)
    assert (~known).sum() == 10 and yaw[known].max() > np.pi  # crossed +π without a jump
    assert np.abs(np.diff(yaw[known])).max() < 0.3  # steps of <= 0.02 rad, 11 of them across the gap
    assert _imu(orientation=False).yaw is None


# ------------------------------------------------------------------------------ selection and errors

def test_several_imus_need_a_name(tmp_path, base):
    two = dataclasses.replace(base, imu=_imu(), extras=(dataclasses.replace(_imu(seed=9), topic="/imu2"),))
    path = write_log(tmp_path / "two.mcap", two)
    auto = read_log(path)
    assert auto.imu is None
    assert any("several sensor_msgs/msg/Imu channels" in n and "name one as imu_topic" in n for n in auto.notes)
    named = read_log(path, imu_topic="/imu2")
    np.testing.assert_array_equal(named.imu.angular_velocity, _imu(seed=9).angular_velocity)
    with pytest.raises(LogError, match=r"no channel /imu3 for the IMU \(channels: /imu/data, /imu2, /joint_states, /pose\)"):
        read_log(path, imu_topic="/imu3")
    with pytest.raises(LogError, match=r"channel /pose has schema 'geometry_msgs/msg/PoseStamped'.*unknown for the IMU, "
                                       r"expected sensor_msgs/msg/Imu"):
        read_log(path, imu_topic="/pose")
    with pytest.raises(LogError, match=r"channel /imu2 has schema 'sensor_msgs/msg/Imu'.*unknown for the twist"):
        read_log(path, twist_topic="/imu2")


def _imu_file(tmp_path, base, imu, name="i.mcap"):
    return write_log(tmp_path / name, dataclasses.replace(base, imu=imu), chunk_size=SMALL_CHUNKS)


def _library_imu_file(path, base, imu: ImuTrack):
    """joints and the IMU written by mcap-ros2-support's writer, every quantity marked measured."""
    f = Ros2File(path)
    for k, t in enumerate(base.joints.time):
        ns = int(round(t * 1e9))
        f.write("/joint_states", "joint_state", {
            "header": {"stamp": stamp(ns), "frame_id": ""}, "name": list(base.joints.names),
            "position": base.joints.position[k].tolist(), "velocity": base.joints.velocity[k].tolist(),
            "effort": []}, ns)
    for k, t in enumerate(imu.time):
        ns = int(round(t * 1e9))
        f.write("/imu", "imu", {
            "header": {"stamp": stamp(ns), "frame_id": "imu"},
            "orientation": dict(zip("xyzw", imu.orientation[k].tolist())), "orientation_covariance": [0.0] * 9,
            "angular_velocity": dict(zip("xyz", imu.angular_velocity[k].tolist())),
            "angular_velocity_covariance": [0.0] * 9,
            "linear_acceleration": dict(zip("xyz", imu.linear_acceleration[k].tolist())),
            "linear_acceleration_covariance": [0.0] * 9}, ns)
    f.close()
    return path


def test_bad_imu_values_refused_when_named_left_out_when_picked(tmp_path, base):
    imu = _imu()
    imu = dataclasses.replace(imu, orientation=_quat(np.linspace(0, 1, 900)),
                              linear_acceleration=np.nan_to_num(imu.linear_acceleration))
    accel = imu.linear_acceleration.copy()
    accel[200, 1] = np.inf  # marked measured (covariance 0), but not finite
    path = _library_imu_file(tmp_path / "i.mcap", base, dataclasses.replace(imu, linear_acceleration=accel))
    t = imu.time[200]
    with pytest.raises(LogError, match=rf"i.mcap: channel /imu at stamp {t:.3f} s: non-finite linear acceleration"):
        read_log(path, imu_topic="/imu")
    auto = read_log(path)
    assert auto.imu is None and auto.joints is not None
    assert any("non-finite linear acceleration" in n and "the IMU is not read (name it as imu_topic" in n
               for n in auto.notes)
    quat = imu.orientation.copy()
    quat[300] = [0.0, 0.0, 0.0, 0.0]  # a driver that leaves the orientation zero without marking it
    path = _library_imu_file(tmp_path / "q.mcap", base, dataclasses.replace(imu, orientation=quat))
    with pytest.raises(LogError, match=r"is not a unit quaternion \(norm 0\); an IMU without orientation sets "
                                       r"orientation_covariance\[0\] = -1"):
        read_log(path, imu_topic="/imu")
    times = imu.time.copy()
    times[400] = times[399]
    path = _imu_file(tmp_path, base, dataclasses.replace(imu, time=times), "r.mcap")
    with pytest.raises(LogError, match=r"channel /imu/data: stamps repeat"):
        read_log(path, imu_topic="/imu/data")


def test_imu_covering_too_little_of_the_wheels(tmp_path, base):
    short = _imu(n=200)  # 0.4 s of the joints' 2 s
    path = _imu_file(tmp_path, base, short)
    with pytest.raises(LogError, match=r"channel /imu/data covers .* overlaps only 20% of channel /joint_states"):
        read_log(path, imu_topic="/imu/data")
    auto = read_log(path)
    assert auto.imu is None and any("overlaps only 20%" in n for n in auto.notes)
    assert read_log(path, imu_topic="/imu/data", min_coverage=None).imu.time.size == 200


def _cut_message(good, path, broken: str):
    """``good`` rewritten by mcap's plain writer with message 50 of channel ``broken`` cut to 20 bytes."""
    with open(good, "rb") as f:
        messages = [(c.topic, s.name, m.log_time, m.data) for s, c, m in make_reader(f).iter_messages()]
    channels = []
    for topic in dict.fromkeys(m[0] for m in messages):
        name = next(m[1] for m in messages if m[0] == topic)
        mine = [(t, d) for tp, _, t, d in messages if tp == topic]
        if topic == broken:
            mine[50] = (mine[50][0], mine[50][1][:20])
        kind = msgdefs.kind_of(name)
        channels.append((topic, name, "ros2msg", msgdefs.ros2_schema_text(kind).encode(), "cdr", mine))
    raw_file(path, channels)
    return path, [(m[0], m[2]) for m in messages]


def _broken_imu_file(tmp_path, base):
    """joints + pose by omnijax's writer, and an Imu channel whose message 50 is cut to 20 bytes."""
    return _cut_message(_imu_file(tmp_path, base, _imu()), tmp_path / "broken.mcap", "/imu/data")


def test_a_broken_imu_message(tmp_path, capsys, base):
    path, messages = _broken_imu_file(tmp_path, base)
    log_ns = [t for tp, t in messages if tp == "/imu/data"][50]
    with pytest.raises(LogError, match=rf"broken.mcap: channel /imu/data \(sensor_msgs/msg/Imu\) at log time "
                                       rf"{log_ns / 1e9:.3f} s: undecodable message") as info:
        read_log(path, imu_topic="/imu/data")
    assert "\n" not in str(info.value)
    auto = read_log(path)
    assert auto.imu is None and auto.joints.time.size == base.joints.time.size
    assert any("undecodable message" in n and "the IMU is not read" in n for n in auto.notes)
    capsys.readouterr()
    assert main(["inspect", str(path), "--imu-topic", "/imu/data"]) == 2
    assert "undecodable message" in capsys.readouterr().err


def test_a_broken_odometry_nobody_asked_for(tmp_path, full):
    """A broken Odometry channel that is neither the named pose nor a named twist: a note, the rest read."""
    good = write_log(tmp_path / "good.mcap", full)
    path, _ = _cut_message(good, tmp_path / "b.mcap", "/wheel_odom")
    got = read_log(path, pose_topic="/pose")
    assert got.twist.topic == "/twist" and got.imu is not None
    assert any("channel /wheel_odom" in n and "undecodable message" in n and n.endswith("not read as a twist")
               for n in got.notes)
    with pytest.raises(LogError, match="channel /wheel_odom .*undecodable message"):
        read_log(path, pose_topic="/pose", twist_topic="/wheel_odom")


def test_a_truncated_file_keeps_the_intact_imu(tmp_path, capsys, base):
    good = _imu_file(tmp_path, base, _imu())
    data = good.read_bytes()
    with open(good, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    cut_chunk = chunks[len(chunks) // 2]
    cut = cut_chunk.chunk_start_offset + cut_chunk.chunk_length // 2
    path = tmp_path / "cut.mcap"
    path.write_bytes(data[:cut])
    got = read_log(path, imu_topic="/imu/data", min_coverage=None)
    assert any("file truncated" in n for n in got.notes)
    imu = _imu()
    n = got.imu.time.size
    assert 0 < n < imu.time.size
    np.testing.assert_array_equal(got.imu.angular_velocity, imu.angular_velocity[:n])
    assert got.imu.time[-1] < cut_chunk.message_end_time / 1e9
    capsys.readouterr()
    assert main(["inspect", str(path), "--allow-damage"]) == 0
    out = capsys.readouterr().out
    assert f"IMU for a fit:        /imu/data imu_link ({n} samples" in out


def test_inspect_lists_the_streams_and_their_uses(tmp_path, capsys, full):
    path = write_log(tmp_path / "s.mcap", full)
    capsys.readouterr()
    assert main(["inspect", str(path), "--pose-topic", "/pose", "--twist-topic", "/wheel_odom"]) == 0
    out = capsys.readouterr().out
    assert "  /imu/data: yaw rate (with a bias) and body acceleration" in out
    assert "  /wheel_odom: a pose and a body twist; the wheels' own odometry, or an EKF fed by it, cannot" in out
    assert "IMU for a fit:        /imu/data imu_link (900 samples at 500.0 Hz" in out
    assert "yaw rate, acceleration, orientation)" in out
    assert "twist for a fit:      /wheel_odom in base_link (400 samples at 200.0 Hz" in out
    assert main(["inspect", str(path), "--pose-topic", "/wheel_odom", "--twist-topic", "/wheel_odom", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["fit"]["twist"]["same_channel_as_pose"] is True
    assert report["fit"]["imu"]["has_orientation"] is True and report["fit"]["imu"]["samples"] == 900
    assert {c["topic"]: c["kind"] for c in report["channels"]}["/twist"] == "twist_stamped"


def test_writer_refuses_ambiguous_extras(tmp_path, base):
    pose = PoseTrack(base.pose.time, base.pose.pose, "/o", "odom", "base_link")
    with pytest.raises(InputError, match=r"extras\[0\] has no topic"):
        write_log(tmp_path / "x.mcap", dataclasses.replace(base, extras=(dataclasses.replace(pose, topic=""),)))
    with pytest.raises(InputError, match="two PoseTracks on topic /o"):
        write_log(tmp_path / "x.mcap", dataclasses.replace(base, extras=(pose, pose)))
    twist = TwistTrack(base.joints.time, np.zeros((base.joints.time.size, 3)), "/o", "base_link")
    with pytest.raises(InputError, match="on /o .* must have the same times"):
        write_log(tmp_path / "x.mcap", dataclasses.replace(base, extras=(pose, twist)))
    twist = TwistTrack(pose.time, np.zeros((pose.time.size, 3)), "/o", "imu_link")
    with pytest.raises(InputError, match="in frame 'imu_link', an Odometry's twist is in its child frame 'base_link'"):
        write_log(tmp_path / "x.mcap", dataclasses.replace(base, extras=(pose, twist)))
    with pytest.raises(InputError, match="two streams on topic /pose"):
        write_log(tmp_path / "x.mcap", dataclasses.replace(base, extras=(dataclasses.replace(pose, topic="/pose"),)))
    bad = dataclasses.replace(_imu(), angular_velocity=np.zeros((3, 3)))
    with pytest.raises(InputError, match=r"imu.angular_velocity must have shape \(T, 3\) = \(900, 3\), got \(3, 3\)"):
        write_log(tmp_path / "x.mcap", dataclasses.replace(base, imu=bad))


def test_written_imu_marks_unmeasured_quantities(tmp_path, base):
    """ROS's convention in the file itself: covariance[0] = -1 where a quantity is not measured."""
    path = write_log(tmp_path / "m.mcap", dataclasses.replace(base, imu=_imu(orientation=False)), encoding="json")
    with open(path, "rb") as f:
        msgs = [json.loads(m.data) for _, c, m in make_reader(f).iter_messages() if c.topic == "/imu/data"]
    assert all(m["orientation_covariance"][0] == -1.0 for m in msgs)
    assert [k for k, m in enumerate(msgs) if m["linear_acceleration_covariance"][0] == -1.0] == [5, 6, 7, 8]
    got = read_log(path)
    assert got.imu.orientation is None
    unmeasured = np.zeros(900, bool)
    unmeasured[5:9] = True
    np.testing.assert_array_equal(np.isnan(got.imu.linear_acceleration).any(axis=1), unmeasured)
