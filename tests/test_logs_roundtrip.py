"""write_log -> read_log round trips, bags, stamps, selection; the columnar path against mcap-ros2-support."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2._dynamic import serialize_dynamic
from mcap_ros2.decoder import DecoderFactory

from tests.logs_helpers import NAMES, NS, Ros2File, joint_msg, make_log, pose_msg, raw_file, transform
from omnijax.errors import LogError, SpecError
from omnijax.logs import JointStates, Log, LogMapping, read_log, write_bag, write_log
from omnijax.logs import cdr, msgdefs
from omnijax.logs.decode import decode_channel
from omnijax.logs.mcapfile import scan_path

# φ goes x, y, φ -> quaternion (sin φ/2, cos φ/2) -> atan2 -> unwrap (+2πk): each step
# rounds once, so φ comes back within a few ulp of |φ| + 2π, not bit for bit.
PHI_TOL = 1e-13
ENCODINGS = ("ros2", "json")
POSE_TYPES = ("pose_stamped", "odometry", "tf")


def assert_same(got: Log, want: Log) -> None:
    np.testing.assert_array_equal(got.joints.time, want.joints.time)
    for name in ("position", "velocity", "effort"):
        np.testing.assert_array_equal(getattr(got.joints, name), getattr(want.joints, name))
    assert got.joints.names == want.joints.names
    np.testing.assert_array_equal(got.pose.time, want.pose.time)
    np.testing.assert_array_equal(got.pose.pose[:, :2], want.pose.pose[:, :2])
    np.testing.assert_allclose(got.pose.pose[:, 2], want.pose.pose[:, 2], rtol=0, atol=PHI_TOL)
    assert got.pose.pose.dtype == np.float64 and got.joints.position.dtype == np.float64


@pytest.fixture(scope="module")
def log():
    return make_log()


@pytest.mark.parametrize("encoding", ENCODINGS)
@pytest.mark.parametrize("pose_type", POSE_TYPES)
def test_round_trip_exact(tmp_path, log, encoding, pose_type):
    path = write_log(tmp_path / "log.mcap", log, encoding=encoding, pose_type=pose_type)
    got = read_log(path)
    assert_same(got, log)
    assert got.pose.frame_id == "odom"
    assert got.pose.topic == {"pose_stamped": "/pose", "odometry": "/odom", "tf": "/tf"}[pose_type]
    assert got.joints.topic == "/joint_states" and got.source == str(path)
    assert any("using joint channel /joint_states" in n for n in got.notes)
    assert any("using pose source" in n and "(the only one)" in n for n in got.notes)
    # A named topic is not "the only one": only its child frame may have been chosen here.
    named = read_log(path, pose_topic=got.pose.topic)
    assert not any("using pose source" in n for n in named.notes)
    if pose_type != "pose_stamped":
        assert any(f"using child frame base_link of the named pose topic {got.pose.topic}" in n for n in named.notes)
    # φ really crosses ±π in this log: the unwrap is exercised
    assert np.ptp(log.pose.pose[:, 2]) > 2 * np.pi


@pytest.mark.parametrize("compression", ("zstd", "lz4", "none"))
def test_compressions_and_small_chunks(tmp_path, log, compression):
    path = write_log(tmp_path / "log.mcap", log, compression=compression, chunk_size=2000)
    assert_same(read_log(path), log)


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_missing_effort_reads_as_nan(tmp_path, encoding):
    log = make_log(effort=False)
    got = read_log(write_log(tmp_path / "log.mcap", log, encoding=encoding))
    assert np.isnan(got.joints.effort).all()
    np.testing.assert_array_equal(got.joints.velocity, log.joints.velocity)


def test_bag_directory_in_split_order(tmp_path, log):
    bag = write_bag(tmp_path / "run", log, splits=12)
    files = sorted(p.name for p in bag.glob("*.mcap"))
    assert "run_10.mcap" in files and len(files) == 12
    assert_same(read_log(bag), log)
    # without metadata.yaml the split index orders the files (run_10 after run_9, not after run_1)
    (bag / "metadata.yaml").unlink()
    assert_same(read_log(bag), log)


def test_bag_metadata_lists_files(tmp_path, log):
    bag = write_bag(tmp_path / "b", log, splits=2, encoding="json", pose_type="odometry")
    text = (bag / "metadata.yaml").read_text()
    assert "relative_file_paths:\n    - b_0.mcap\n    - b_1.mcap" in text
    assert f"message_count: {len(log.joints.time) + len(log.pose.time)}" in text
    assert_same(read_log(bag), log)


def test_stamp_fallback_and_log_time_mode(tmp_path, log):
    offset = 0.0125  # s, a recorder receiving late
    stamped = write_log(tmp_path / "a.mcap", log, log_time_offset=offset)
    got = read_log(stamped)  # header stamps win over log times
    np.testing.assert_array_equal(got.joints.time, log.joints.time)
    late = read_log(stamped, stamp="log_time")
    want = (np.rint(log.joints.time * 1e9).astype(np.int64) + int(offset * 1e9)) / 1e9
    np.testing.assert_array_equal(late.joints.time, want)
    zero = read_log(write_log(tmp_path / "b.mcap", log, log_time_offset=offset, header_stamps=False))
    np.testing.assert_array_equal(zero.joints.time, want)
    assert any("zero header stamp: used their log time" in n for n in zero.notes)


def test_wall_clock_origin_keeps_nanoseconds(tmp_path):
    origin = 1_765_000_000 * NS + 123_456_789  # a 2025 wall-clock stamp, not a whole second
    log = make_log(origin_ns=origin)
    got = read_log(write_log(tmp_path / "w.mcap", log))
    # times restart at the whole second before the first stamp, with ns kept exactly
    assert got.time_origin_ns == (origin + int(log.joints.time[0] * 1e9)) // NS * NS
    stamps = np.rint(log.joints.time * 1e9).astype(np.int64) + origin
    np.testing.assert_array_equal(got.joints.time, (stamps - got.time_origin_ns) / 1e9)
    np.testing.assert_array_equal(np.diff(np.rint(got.joints.time * 1e9)), 5_000_000)
    again = read_log(write_log(tmp_path / "w2.mcap", got))
    np.testing.assert_array_equal(again.joints.time, got.joints.time)
    assert read_log(tmp_path / "w.mcap", time_origin="zero").time_origin_ns == 0


def test_mapping_dict_reorders_joints(tmp_path, log):
    path = write_log(tmp_path / "m.mcap", log)
    order = ("rear_right", "front_left")
    got = read_log(path, {"joint_topic": "/joint_states", "joint_names": list(order), "pose_topic": "/pose"})
    assert got.joints.names == order
    np.testing.assert_array_equal(got.joints.position, log.joints.position[:, [3, 0]])
    with pytest.raises(SpecError, match="unknown key 'joint_topics'"):
        read_log(path, {"joint_topics": "/joint_states"})
    with pytest.raises(SpecError, match="stamp must be"):
        read_log(path, LogMapping(stamp="publish_time"))
    with pytest.raises(SpecError, match="unknown option 'stmap'"):
        read_log(path, stmap="header")


def _two_sources(path):
    f = Ros2File(path)
    for k in range(50):
        ns = NS + k * 10_000_000
        f.write("/joint_states", "joint_state", joint_msg(ns, ("a", "b"), [k, -k], [1, 2]), ns)
        f.write("/arm/joint_states", "joint_state", joint_msg(ns, ("elbow",), [0.5]), ns)
        f.write("/tf", "tf", {"transforms": [transform(ns, "odom", "base_link", 0.01 * k, 0.0, 0.02 * k),
                                             transform(ns, "map", "odom", 1.0, 2.0, 0.1)]}, ns)
        f.write("/mocap/pose", "pose_stamped", pose_msg(ns, 0.01 * k, 0.5, 0.02 * k, "world"), ns)
    f.close()


def test_ambiguous_sources_need_a_mapping(tmp_path):
    path = tmp_path / "two.mcap"
    _two_sources(path)
    with pytest.raises(LogError, match=r"several JointState channels: /joint_states .*; /arm/joint_states"):
        read_log(path)
    with pytest.raises(LogError, match=r"several pose sources: /mocap/pose .*; /tf .*child frame base_link\); "
                                       r"/tf .*child frame odom\): name the one to use as pose_topic and child_frame"):
        read_log(path, joint_topic="/joint_states")
    with pytest.raises(LogError, match=r"several child frames on /tf.*base_link.*odom"):
        read_log(path, joint_topic="/joint_states", pose_topic="/tf")
    got = read_log(path, joint_topic="/joint_states", pose_topic="/tf", child_frame="base_link")
    np.testing.assert_array_equal(got.pose.pose[:, 0], 0.01 * np.arange(50))
    np.testing.assert_allclose(got.pose.pose[:, 2], 0.02 * np.arange(50), rtol=0, atol=PHI_TOL)
    assert got.pose.child_frame_id == "base_link" and got.pose.frame_id == "odom"
    mocap = read_log(path, joint_topic="/joint_states", pose_topic="/mocap/pose")
    assert mocap.pose.frame_id == "world"
    np.testing.assert_array_equal(mocap.joints.position, np.stack([np.arange(50), -np.arange(50)], 1))
    assert np.isnan(mocap.joints.effort).all()


def _library_decoded(path, topic):
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [(m.log_time, msg) for _, _, m, msg in reader.iter_decoded_messages(topics=[topic])]


def test_columnar_matches_mcap_ros2_field_by_field(tmp_path):
    """Mixed layouts on one channel (names reordered, a frame_id, an effort-less message,
    a different joint set): the columnar path and mcap-ros2-support must agree message by message."""
    path = tmp_path / "mixed.mcap"
    rng = np.random.default_rng(3)
    f = Ros2File(path, chunk_size=3000)
    for k in range(300):
        ns = NS + k * 1_000_000
        names, frame = ("a", "b", "c"), ""
        if k % 7 == 3:
            names = ("c", "a", "b")  # same length, other order: structural bytes differ
        if k % 11 == 5:
            frame = "base"
        vals = rng.normal(size=(3, 3))
        eff = [] if k % 13 == 4 else vals[2]
        f.write("/js", "joint_state", joint_msg(ns, names, vals[0], vals[1], eff, frame), ns)
        f.write("/odom", "odometry", {
            "header": {"stamp": {"sec": 1, "nanosec": k * 1_000_000}, "frame_id": "odom"},
            "child_frame_id": "base_link" if k % 5 else "base_footprint",
            "pose": {"pose": pose_msg(ns, *rng.normal(size=3))["pose"], "covariance": list(rng.normal(size=36))},
            "twist": {"twist": {"linear": {"x": 1.0, "y": 2.0, "z": 3.0}, "angular": {"x": 0.0, "y": 0.0, "z": 1.0}},
                      "covariance": [0.0] * 36}}, ns)
    f.close()
    scan = scan_path(path)
    by_topic = {ch.topic: ch for ch in scan.channels.values()}
    fast, _ = decode_channel(str(path), by_topic["/js"], "joint_state", columnar=True)
    assert any(b.columnar for b in fast) and any(not b.columnar for b in fast)
    rows = {}
    for b in fast:
        for i in range(len(b.log_ns)):
            rows[int(b.log_ns[i])] = (b.names, int(b.stamp_ns[i]),
                                      *(None if a is None else a[i].tolist() for a in (b.position, b.velocity, b.effort)))
    library = _library_decoded(path, "/js")
    assert len(rows) == len(library) == 300
    for log_time, msg in library:
        names, st, p, v, e = rows[log_time]
        assert names == tuple(msg.name)
        assert st == msg.header.stamp.sec * NS + msg.header.stamp.nanosec
        assert p == list(msg.position) and v == list(msg.velocity)
        assert (e or []) == list(msg.effort)
    fast_pose, _ = decode_channel(str(path), by_topic["/odom"], "odometry", columnar=True)
    assert any(b.columnar for b in fast_pose)
    got = {}
    for b in fast_pose:
        for i in range(len(b.log_ns)):
            got[int(b.log_ns[i])] = (b.child_frame_id, int(b.stamp_ns[i]), b.xyz[i].tolist(), b.quat[i].tolist())
    for log_time, msg in _library_decoded(path, "/odom"):
        child, st, xyz, quat = got[log_time]
        pose = msg.pose.pose
        assert child == msg.child_frame_id
        assert st == msg.header.stamp.sec * NS + msg.header.stamp.nanosec
        assert xyz == [pose.position.x, pose.position.y, pose.position.z]
        assert quat == [pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w]


@pytest.mark.parametrize("encoding", ENCODINGS)
@pytest.mark.parametrize("pose_type", POSE_TYPES)
def test_columnar_equals_reference_reader(tmp_path, log, pose_type, encoding):
    """Batch decoding (CDR columns, JSON arrays) equals message-by-message decoding."""
    path = write_log(tmp_path / "c.mcap", log, pose_type=pose_type, chunk_size=5000, encoding=encoding)
    fast, slow = read_log(path), read_log(path, columnar=False)
    for a, b in ((fast.joints, slow.joints), (fast.pose, slow.pose)):
        for name in ("time", "position", "velocity", "effort", "pose"):
            if hasattr(a, name):
                np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def test_cdr_encoder_is_byte_identical_to_mcap_ros2():
    rng = np.random.default_rng(1)
    n = 5
    vals = rng.normal(size=(n, 3))
    sec, nsec = np.arange(n) + 7, np.arange(n) * 1000 + 3
    cases = [
        ("joint_state", cdr.joint_state_layout("", NAMES[:3], 3, 3, 0),
         {"stamp.sec": sec, "stamp.nanosec": nsec, "position": vals, "velocity": -vals, "effort": vals[:, :0]},
         lambda i: {"header": {"stamp": {"sec": int(sec[i]), "nanosec": int(nsec[i])}, "frame_id": ""},
                    "name": list(NAMES[:3]), "position": vals[i].tolist(), "velocity": (-vals[i]).tolist(),
                    "effort": []}),
        ("pose_stamped", cdr.pose_stamped_layout("map"),
         {"stamp.sec": sec, "stamp.nanosec": nsec, "position": vals, "orientation": np.c_[vals, vals[:, :1]]},
         lambda i: {"header": {"stamp": {"sec": int(sec[i]), "nanosec": int(nsec[i])}, "frame_id": "map"},
                    "pose": {"position": dict(zip("xyz", vals[i].tolist())),
                             "orientation": dict(zip("xyzw", np.r_[vals[i], vals[i, :1]].tolist()))}}),
        ("tf", cdr.tf_layout([("odom", "base_link")]),
         {"0.stamp.sec": sec, "0.stamp.nanosec": nsec, "0.position": vals, "0.orientation": np.c_[vals, vals[:, :1]]},
         lambda i: {"transforms": [{"header": {"stamp": {"sec": int(sec[i]), "nanosec": int(nsec[i])},
                                               "frame_id": "odom"}, "child_frame_id": "base_link",
                                    "transform": {"translation": dict(zip("xyz", vals[i].tolist())),
                                                  "rotation": dict(zip("xyzw", np.r_[vals[i], vals[i, :1]].tolist()))}}]}),
    ]
    for kind, layout, fields, msg in cases:
        name = msgdefs.ros2_schema_name(kind)
        encode = serialize_dynamic(name, msgdefs.ros2_schema_text(kind))[name]
        rows = cdr.encode_rows(layout, fields)
        for i in range(n):
            assert rows[i].tobytes() == encode(msg(i)), kind
    # Odometry: the covariance and twist slots the writer leaves zero
    layout = cdr.odometry_layout("odom", "base_link")
    name = msgdefs.ros2_schema_name("odometry")
    encode = serialize_dynamic(name, msgdefs.ros2_schema_text("odometry"))[name]
    want = encode({"header": {"stamp": {"sec": 3, "nanosec": 4}, "frame_id": "odom"}, "child_frame_id": "base_link",
                   "pose": {"pose": {"position": {"x": 1.0, "y": 2.0, "z": 0.0},
                                     "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
                            "covariance": [0.0] * 36},
                   "twist": {"twist": {"linear": {"x": 0.0, "y": 0.0, "z": 0.0},
                                       "angular": {"x": 0.0, "y": 0.0, "z": 0.0}}, "covariance": [0.0] * 36}})
    got = cdr.encode_rows(layout, {"stamp.sec": [3], "stamp.nanosec": [4], "position": [[1.0, 2.0, 0.0]],
                                   "orientation": [[0.0, 0.0, 0.0, 1.0]]})
    assert got[0].tobytes() == want


@pytest.mark.parametrize("schema_text", ["", "empty-deps"])
def test_schema_gaps_use_carried_definitions(tmp_path, log, schema_text):
    """An empty schema, or one without its dependency sections, still decodes (with a note)."""
    good = tmp_path / "good.mcap"
    write_log(good, log)
    with open(good, "rb") as f:
        messages = [(m.log_time, m.data, c.topic) for _, c, m in make_reader(f).iter_messages()]
    channels = []
    for kind, topic in (("joint_state", "/joint_states"), ("pose_stamped", "/pose")):
        text = "" if schema_text == "" else msgdefs.MSG_TEXT[msgdefs.KIND_TYPE[kind]]
        channels.append((topic, msgdefs.ros2_schema_name(kind), "ros2msg", text.encode(), "cdr",
                         [(t, d) for t, d, tp in messages if tp == topic]))
    path = tmp_path / "gaps.mcap"
    raw_file(path, channels)
    got = read_log(path)
    assert_same(got, log)
    reason = "its schema is empty" if schema_text == "" else "its schema fails"
    assert any(reason in n and "decoded with omnijax's own sensor_msgs/msg/JointState definition" in n
               for n in got.notes)


def test_hand_written_json_file(tmp_path):
    """JSON messages from another writer (fields as documented, ints where floats are whole)."""
    js = [(NS + k * 10**7, json.dumps({"header": {"stamp": {"sec": 1, "nanosec": k * 10**7}, "frame_id": ""},
                                        "name": ["l", "r"], "position": [k, 2 * k], "velocity": [1, 1.5],
                                        "effort": []}).encode()) for k in range(20)]
    ps = [(NS + k * 10**7, json.dumps(pose_msg(NS + k * 10**7, k * 0.1, 0, 0.0)).encode()) for k in range(20)]
    path = tmp_path / "j.mcap"
    raw_file(path, [("/js", "sensor_msgs/msg/JointState", "jsonschema", msgdefs.json_schema_text("joint_state").encode(),
                     "json", js),
                    ("/p", "geometry_msgs/msg/PoseStamped", "jsonschema", b"", "json", ps)])
    got = read_log(path)
    np.testing.assert_array_equal(got.joints.position, np.stack([np.arange(20), 2 * np.arange(20)], 1))
    np.testing.assert_array_equal(got.pose.time, (NS + 10**7 * np.arange(20)) / 1e9)
    assert got.joints.names == ("l", "r") and np.isnan(got.joints.effort).all()


def test_json_schema_text_is_valid_json():
    for kind in msgdefs.KIND_TYPE:
        schema = json.loads(msgdefs.json_schema_text(kind))
        assert schema["title"] == msgdefs.ros2_schema_name(kind)
        assert schema["type"] == "object"


def test_write_log_rejects_bad_shapes(tmp_path):
    t = np.arange(3.0)
    bad = Log(JointStates(t, np.zeros((3, 2)), np.zeros((3, 1)), np.zeros((3, 2)), ("a", "b")), None)
    with pytest.raises(ValueError, match=r"joints.velocity must have shape \(T, N\) = \(3, 2\), got \(3, 1\)"):
        write_log(tmp_path / "x.mcap", bad)
    with pytest.raises(ValueError, match="encoding must be 'ros2' or 'json'"):
        write_log(tmp_path / "x.mcap", make_log(), encoding="ros1")


def test_joints_only_log(tmp_path):
    log = make_log()
    only = Log(log.joints, None)
    got = read_log(write_log(tmp_path / "j.mcap", only))
    assert got.pose is None and any("no pose channel" in n for n in got.notes)
    np.testing.assert_array_equal(got.joints.position, log.joints.position)


def test_sim_time_starting_at_zero_is_not_a_missing_stamp(tmp_path):
    """A first stamp of exactly 0 followed by set stamps is t = 0, even when log times lag."""
    log = make_log(start_ns=0)
    assert log.joints.time[0] == 0.0
    got = read_log(write_log(tmp_path / "z.mcap", log, log_time_offset=0.02))
    np.testing.assert_array_equal(got.joints.time, log.joints.time)
    assert not any("zero header stamp" in n for n in got.notes)


def test_other_channels_are_skipped_not_decoded(tmp_path, log):
    """Camera-sized messages on an unknown schema: their chunks are skipped via the summary's
    chunk index and their bytes are not kept; the fit channels read as usual."""
    good = write_log(tmp_path / "g.mcap", log)
    with open(good, "rb") as f:
        msgs = [(c.topic, m.log_time, m.data) for _, c, m in make_reader(f).iter_messages()]
    image = bytes(range(256)) * 400  # 100 kB
    channels = [("/camera/image_raw", "sensor_msgs/msg/Image", "ros2msg", b"uint8[] data\n", "cdr",
                 [(NS + k * 10**8, image) for k in range(30)])]
    for kind, topic in (("joint_state", "/joint_states"), ("pose_stamped", "/pose")):
        channels.append((topic, msgdefs.ros2_schema_name(kind), "ros2msg", msgdefs.ros2_schema_text(kind).encode(),
                         "cdr", [(t, d) for tp, t, d in msgs if tp == topic]))
    # one mixed chunk: the camera's last message shares it with the first joint states
    channels[0][5].append((NS + 31 * 10**8, image))
    path = tmp_path / "camera.mcap"
    raw_file(path, channels)
    assert_same(read_log(path), log)
    kept = scan_path(path, keep=lambda topic, schema: schema != "sensor_msgs/msg/Image")
    assert kept.chunks_skipped >= 2
    held = {id(p.buffer): p.buffer.nbytes for ch in kept.channels.values() for p in ch.pieces}
    assert sum(held.values()) < len(image)  # the image bytes were not kept
    full = scan_path(path)
    assert {ch.topic: ch.count for ch in full.channels.values()}["/camera/image_raw"] == 31


def test_big_endian_cdr_goes_through_mcap_ros2(tmp_path):
    """A big-endian payload (encapsulation 00 00) must not be read by the little-endian columns."""
    def payload(k):
        frame = b"map\0"
        head = b"\0\0\0\0" + struct.pack(">iI", 5, k * 1000) + struct.pack(">I", len(frame)) + frame
        head += b"\0" * ((-(len(head) - 4)) % 8)
        return head + struct.pack(">7d", 0.5 * k, -1.0, 0.0, 0.0, 0.0, np.sin(0.05 * k), np.cos(0.05 * k))

    path = tmp_path / "be.mcap"
    raw_file(path, [("/pose", msgdefs.ros2_schema_name("pose_stamped"), "ros2msg",
                     msgdefs.ros2_schema_text("pose_stamped").encode(), "cdr",
                     [(5 * NS + k * 1000, payload(k)) for k in range(10)])])
    got = read_log(path)
    np.testing.assert_array_equal(got.pose.pose[:, 0], 0.5 * np.arange(10))
    np.testing.assert_allclose(got.pose.pose[:, 2], 0.1 * np.arange(10), rtol=0, atol=PHI_TOL)
    np.testing.assert_array_equal(got.pose.time, (5 * NS + 1000 * np.arange(10)) / 1e9)
    scan = scan_path(path)
    blocks, _ = decode_channel(str(path), next(iter(scan.channels.values())), "pose_stamped")
    assert not any(b.columnar for b in blocks)
