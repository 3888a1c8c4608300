"""Bad input, each on a real broken file: the reader's one-line message and `omnijax inspect`'s exit status."""

from __future__ import annotations

import io
import json
import re

import numpy as np
import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader

from omnijax.cli import main
from omnijax.errors import LogError
from omnijax.logs import JointStates, Log, PoseTrack, read_log, write_log
from omnijax.logs import msgdefs
from tests.logs_helpers import NAMES, NS, Ros2File, joint_msg, make_log, pose_msg, raw_file

SMALL_CHUNKS = 4000  # bytes: ~25 messages per chunk, so a file has dozens of chunks to damage


def inspect(capsys, *argv):
    """Run `omnijax inspect`; returns (exit status, stderr lines)."""
    capsys.readouterr()
    status = main(["inspect", *map(str, argv)])
    return status, capsys.readouterr().err.strip().splitlines()


def assert_refused(capsys, path, pattern, *flags, **mapping):
    """read_log raises LogError matching pattern; inspect exits 2 with that one line."""
    with pytest.raises(LogError, match=pattern) as info:
        read_log(path, **mapping)
    message = str(info.value)
    assert "\n" not in message and str(path) in message
    status, err = inspect(capsys, path, *flags)
    assert status == 2
    assert len(err) == 1 and err[0].startswith("omnijax inspect: error: ") and err[0].endswith(message)


@pytest.fixture(scope="module")
def log():
    return make_log(joint_n=600, pose_n=120)


@pytest.fixture()
def good(tmp_path, log):
    return write_log(tmp_path / "good.mcap", log, chunk_size=SMALL_CHUNKS)


def chunk_indexes(path):
    with open(path, "rb") as f:
        return make_reader(f).get_summary().chunk_indexes


# ------------------------------------------------------------------------------ not a log

def test_not_an_mcap_file(tmp_path, capsys):
    path = tmp_path / "notes.mcap"
    path.write_text("this is a text file\n" * 10)
    assert_refused(capsys, path, r"notes.mcap: not an MCAP file \(starts with b'this is ', expected the MCAP magic")


def test_empty_file(tmp_path, capsys):
    path = tmp_path / "empty.mcap"
    path.write_bytes(b"")
    assert_refused(capsys, path, r"empty.mcap: empty file \(0 bytes\), not an MCAP log")


def test_cut_inside_the_magic(tmp_path, capsys, good):
    path = tmp_path / "stub.mcap"
    path.write_bytes(good.read_bytes()[:5])
    assert_refused(capsys, path, r"file truncated to 5 bytes, inside the MCAP magic")


def test_missing_file_and_empty_directory(tmp_path, capsys):
    assert_refused(capsys, tmp_path / "nope.mcap", r"nope.mcap: no such file")
    (tmp_path / "bag").mkdir()
    assert_refused(capsys, tmp_path / "bag", r"bag: a directory without .mcap files")


# ------------------------------------------------------------------------------ damage kept as notes

def _library_messages_before_cut(data: bytes):
    """Oracle: what mcap's own StreamReader yields from a cut file before it fails."""
    times = []
    try:
        for record in StreamReader(io.BytesIO(data)).records:
            if type(record).__name__ == "Message":
                times.append(record.log_time)
    except (McapError, ValueError, Exception):  # the cut raises EndOfFile or a struct error
        pass
    return np.array(times, np.int64)


def test_truncated_file_keeps_every_intact_chunk(tmp_path, capsys, good, log):
    data = good.read_bytes()
    chunks = chunk_indexes(good)
    cut_chunk = chunks[len(chunks) // 2]
    cut = cut_chunk.chunk_start_offset + cut_chunk.chunk_length // 2
    path = tmp_path / "cut.mcap"
    path.write_bytes(data[:cut])
    got = read_log(path)
    note = next(n for n in got.notes if "file truncated" in n)
    assert f"cut.mcap: file truncated at byte {cut} (record at byte {cut_chunk.chunk_start_offset} incomplete)" in note
    assert (f"the cut chunk held log time {cut_chunk.message_start_time / 1e9:.3f} s to "
            f"{cut_chunk.message_end_time / 1e9:.3f} s") in note
    kept_ns = np.concatenate([np.rint(got.joints.time * 1e9), np.rint(got.pose.time * 1e9)]).astype(np.int64)
    np.testing.assert_array_equal(np.sort(kept_ns), np.sort(_library_messages_before_cut(data[:cut])))
    n = len(got.joints.time)
    assert 0 < n < len(log.joints.time)
    np.testing.assert_array_equal(got.joints.position, log.joints.position[:n])
    np.testing.assert_array_equal(got.pose.pose[:, :2], log.pose.pose[:len(got.pose.time), :2])
    status, err = inspect(capsys, path)
    assert status == 2 and err == [f"omnijax inspect: error: {note}; --allow-damage reads the intact part"]
    status, err = inspect(capsys, path, "--allow-damage")
    assert status == 0 and f"omnijax inspect: warning: {note}" in err
    with pytest.raises(LogError, match="file truncated.*strict: damaged files are refused"):
        read_log(path, strict=True)


# Chunk record: opcode, length, start/end time, size, CRC, "zstd" (4 + 4), records length:
# the compressed records (the zstd frame magic first) begin this many bytes in.
CHUNK_RECORDS_AT = 1 + 8 + 8 + 8 + 8 + 4 + 4 + 4 + 8


@pytest.mark.parametrize("compression, where, reason", [
    ("zstd", "frame", "Unknown frame descriptor|zstd|frame"),  # zstd refuses the frame
    ("zstd", "middle", "CRC mismatch|corrupt|error"),          # decodes to wrong bytes or fails
    ("none", "middle", "CRC mismatch"),                         # only the CRC can tell
])
def test_corrupt_chunk_is_skipped(tmp_path, capsys, log, compression, where, reason):
    good = write_log(tmp_path / "good.mcap", log, chunk_size=SMALL_CHUNKS, compression=compression)
    data = bytearray(good.read_bytes())
    chunk = chunk_indexes(good)[5]
    at = chunk.chunk_start_offset + (CHUNK_RECORDS_AT if where == "frame" else chunk.chunk_length // 2)
    data[at:at + 16] = bytes(16)
    path = tmp_path / "corrupt.mcap"
    path.write_bytes(bytes(data))
    got = read_log(path, max_gap_s=0.05)  # the lost chunk's gap is reported, not refused
    note = next(n for n in got.notes if "corrupt chunk" in n)
    assert f"corrupt.mcap: corrupt chunk at byte {chunk.chunk_start_offset} (" in note
    assert (f"log time {chunk.message_start_time / 1e9:.3f} s to {chunk.message_end_time / 1e9:.3f} s lost"
            in note)
    assert re.search(reason, note, re.IGNORECASE), note
    tj = np.rint(log.joints.time * 1e9)
    kept = (tj < chunk.message_start_time) | (tj > chunk.message_end_time)
    np.testing.assert_array_equal(got.joints.position, log.joints.position[kept])
    np.testing.assert_array_equal(got.joints.time, log.joints.time[kept])
    assert any("gap of" in n and "where the file lost data" in n for n in got.notes)
    status, err = inspect(capsys, path)
    assert status == 2 and err[-1] == f"omnijax inspect: error: {note}; --allow-damage reads the intact part"
    status, err = inspect(capsys, path, "--allow-damage")
    assert status == 0 and f"omnijax inspect: warning: {note}" in err


def test_damaged_record_header_resumes_at_next_indexed_chunk(tmp_path, good, log):
    data = bytearray(good.read_bytes())
    chunks = chunk_indexes(good)
    data[chunks[3].chunk_start_offset] = 0x00  # opcode 0 is invalid in MCAP
    path = tmp_path / "framing.mcap"
    path.write_bytes(bytes(data))
    got = read_log(path)
    note = next(n for n in got.notes if "damaged record" in n)
    assert f"damaged record at byte {chunks[3].chunk_start_offset}" in note
    assert f"skipped to the next indexed chunk at byte {chunks[4].chunk_start_offset}" in note
    tj = np.rint(log.joints.time * 1e9)
    lost = (tj >= chunks[3].message_start_time) & (tj <= chunks[3].message_end_time)
    np.testing.assert_array_equal(got.joints.position, log.joints.position[~lost])


# ------------------------------------------------------------------------------ refused

def test_missing_channel(capsys, good):
    assert_refused(capsys, good, r"good.mcap: no channel /wheels for the wheel joint states "
                                 r"\(channels: /joint_states, /pose\)", "--joint-topic", "/wheels",
                   joint_topic="/wheels")
    assert_refused(capsys, good, r"no channel /mocap for the pose", "--pose-topic", "/mocap", pose_topic="/mocap")


def _foreign(tmp_path, log, schema_name, sch_enc, text, msg_enc, payloads):
    good = write_log(tmp_path / "g.mcap", log)
    with open(good, "rb") as f:
        msgs = [(c.topic, m.log_time, m.data) for _, c, m in make_reader(f).iter_messages()]
    path = tmp_path / "foreign.mcap"
    raw_file(path, [
        ("/joint_states", msgdefs.ros2_schema_name("joint_state"), "ros2msg",
         msgdefs.ros2_schema_text("joint_state").encode(), "cdr", [(t, d) for tp, t, d in msgs if tp == "/joint_states"]),
        ("/thing", schema_name, sch_enc, text, msg_enc, payloads),
    ])
    return path


def test_unknown_schema(tmp_path, capsys, log):
    path = _foreign(tmp_path, log, "foo_msgs/msg/Bar", "ros2msg", b"float64 x\n", "cdr", [(NS, b"\0\1\0\0" + bytes(8))])
    assert_refused(capsys, path, r"foreign.mcap: channel /thing has schema 'foo_msgs/msg/Bar' \(ros2msg, cdr\): "
                                 r"unknown for the pose, expected geometry_msgs/msg/PoseStamped or "
                                 r"nav_msgs/msg/Odometry or tf2_msgs/msg/TFMessage", "--pose-topic", "/thing",
                   pose_topic="/thing")


def test_undecodable_messages(tmp_path, capsys, log):
    path = _foreign(tmp_path, log, "geometry_msgs/msg/PoseStamped", "ros2msg", b"this is not a msg file !!\n", "cdr",
                    [(NS + k, b"\0\1\0\0\7") for k in range(5)])
    assert_refused(capsys, path, r"foreign.mcap: channel /thing \(geometry_msgs/msg/PoseStamped\) at log time "
                                 r"1.000 s: undecodable message \(its schema fails .*with omnijax's "
                                 r"geometry_msgs/msg/PoseStamped definition")


def test_unsupported_message_encoding(tmp_path, capsys, log):
    path = _foreign(tmp_path, log, "geometry_msgs/msg/PoseStamped", "protobuf", b"...", "protobuf", [(NS, b"xx")])
    assert_refused(capsys, path, r"channel /thing \(geometry_msgs/msg/PoseStamped\): message encoding 'protobuf' "
                                 r"is not supported")


def test_joint_names_do_not_match_the_mapping(capsys, good):
    assert_refused(capsys, good, r"good.mcap: channel /joint_states at log time 0.002 s: joint names "
                                 r"\['front_left', 'front_right', 'rear_left', 'rear_right'\] do not match the "
                                 r"mapping's joint_names \['front_left', 'middle'\] \(missing \['middle'\]\)",
                   "--joint-names", "front_left,middle", joint_names=("front_left", "middle"))
    assert_refused(capsys, good, r"channel /joint_states: no message has the mapping's joint_names \['w1', 'w2'\]",
                   "--joint-names", "w1,w2", joint_names=("w1", "w2"))


def test_changing_joint_sets_without_mapping(tmp_path, capsys):
    path = tmp_path / "sets.mcap"
    f = Ros2File(path)
    for k in range(20):
        ns = NS + k * 10**7
        names = ("a", "b") if k < 10 else ("a", "c")
        f.write("/joint_states", "joint_state", joint_msg(ns, names, [k, k]), ns)
    f.close()
    assert_refused(capsys, path, r"channel /joint_states publishes different joint sets \['a', 'b'\] \(from 1.000 s\); "
                                 r"\['a', 'c'\] \(from 1.100 s\): name the wheels as joint_names")


def test_non_finite_values(tmp_path, capsys, log):
    velocity = log.joints.velocity.copy()
    velocity[37, 2] = np.nan
    joints = JointStates(log.joints.time, log.joints.position, velocity, log.joints.effort, log.joints.names)
    path = write_log(tmp_path / "nan.mcap", Log(joints, log.pose))
    assert_refused(capsys, path, rf"nan.mcap: channel /joint_states at stamp {log.joints.time[37]:.3f} s: "
                                 r"non-finite velocity nan of joint rear_left")
    pose = log.pose.pose.copy()
    pose[11, 0] = np.inf
    path = write_log(tmp_path / "inf.mcap", Log(log.joints, PoseTrack(log.pose.time, pose)), pose_type="odometry")
    assert_refused(capsys, path, rf"inf.mcap: channel /odom at stamp {log.pose.time[11]:.3f} s: non-finite position "
                                 r"\[inf, ")


def test_zero_quaternion(tmp_path, capsys):
    path = tmp_path / "q.mcap"
    f = Ros2File(path)
    for k in range(20):
        ns = NS + k * 10**7
        msg = pose_msg(ns, 0.0, 0.0, 0.1)
        if k == 4:
            msg["pose"]["orientation"] = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 0.0}
        f.write("/pose", "pose_stamped", msg, ns)
    f.close()
    assert_refused(capsys, path, r"channel /pose at stamp 1.040 s: orientation \[0.0, 0.0, 0.0, 0.0\] is not a unit "
                                 r"quaternion \(norm 0\)")


@pytest.mark.parametrize("step_ns, words", [(-2_000_000, r"go backwards by 0.002000 s"), (0, r"repeat")])
def test_stamps_backwards_or_repeating(tmp_path, capsys, step_ns, words):
    path = tmp_path / "order.mcap"
    f = Ros2File(path)
    stamp = NS
    for k in range(30):
        stamp += step_ns if k == 12 else 10_000_000
        log_ns = NS + k * 10_000_000 + 500_000  # the recorder's clock keeps going forward
        f.write("/joint_states", "joint_state", joint_msg(stamp, NAMES, [k] * 4, range(4)), log_ns)
    f.close()
    expected_at = NS + 11 * 10_000_000 + 10_000_000 + step_ns
    assert_refused(capsys, path, rf"order.mcap: channel /joint_states: stamps {words} at "
                                 rf"{(expected_at - NS - 10_000_000) / 1e9:.3f} s \(stamp {expected_at / 1e9:.3f} s\) "
                                 r"\(after 1.120 s, message 12 of 30 in log-time order\)")


def test_gap_longer_than_limit(tmp_path, capsys, log):
    """The gap is placed in the channel's own time (a plot's axis), not only in epoch seconds."""
    keep = np.r_[0:200, 350:600]  # 150 samples at 5 ms: a 0.755 s hole
    j = log.joints
    joints = JointStates(j.time[keep], j.position[keep], j.velocity[keep], j.effort[keep], j.names)
    origin = 1_700_000_000 * NS  # wall-clock stamps
    path = write_log(tmp_path / "gap.mcap", Log(joints, log.pose, time_origin_ns=origin))
    since = j.time[199] - j.time[0]
    assert_refused(capsys, path, rf"gap.mcap: channel /joint_states: gap of 0.755 s from {since:.3f} s \(stamp "
                                 rf"{1_700_000_000 + j.time[199]:.3f} s\) to {1_700_000_000 + j.time[350]:.3f} s, "
                                 r"counted from the channel's first stamp \(longer than max_gap_s = 0.5 s\)")
    assert len(read_log(path, max_gap_s=None).joints.time) == len(keep)
    status, _ = inspect(capsys, path, "--max-gap", "1.0")
    assert status == 0


def test_stream_far_shorter_than_the_other(tmp_path, capsys, log):
    p = log.pose
    short = PoseTrack(p.time[:36], p.pose[:36], frame_id="odom")  # 0.875 s of the joints' 2.995 s
    path = write_log(tmp_path / "short.mcap", Log(log.joints, short))
    assert_refused(capsys, path, r"short.mcap: channel /pose covers 0.003 s to 0.878 s, which overlaps only 29% of "
                                 r"channel /joint_states's 0.002 s to 2.997 s \(min_coverage = 0.5\)")
    assert read_log(path, min_coverage=0.2).pose.time.size == 36


def test_several_joint_channels_listed(tmp_path, capsys, log):
    path = tmp_path / "two.mcap"
    f = Ros2File(path)
    for k in range(5):
        ns = NS + k * 10**7
        f.write("/a/joint_states", "joint_state", joint_msg(ns, ("x",), [k]), ns)
        f.write("/b/joint_states", "joint_state", joint_msg(ns, ("y",), [k]), ns)
    f.close()
    assert_refused(capsys, path, r"several JointState channels: /a/joint_states \(sensor_msgs/msg/JointState, cdr, "
                                 r"5 messages\); /b/joint_states .*: name one as joint_topic in the log mapping")


def test_cut_in_the_summary_keeps_all_data(tmp_path, good, log):
    data = good.read_bytes()
    path = tmp_path / "cut_summary.mcap"
    path.write_bytes(data[:len(data) - 60])  # the footer and the end of the summary are gone
    got = read_log(path)
    assert any("inside the summary section after the data: all messages intact" in n for n in got.notes)
    np.testing.assert_array_equal(got.joints.position, log.joints.position)
    np.testing.assert_array_equal(got.pose.time, log.pose.time)


def test_json_garbage_and_missing_fields(tmp_path, capsys):
    schema = msgdefs.json_schema_text("joint_state").encode()
    path = tmp_path / "garbage.mcap"
    raw_file(path, [("/joint_states", "sensor_msgs/msg/JointState", "jsonschema", schema, "json",
                     [(NS, b'{"header": {"stamp": {"sec": 1, "nanosec": 0}'), (NS + 1, b"{}")])])
    assert_refused(capsys, path, r"garbage.mcap: channel /joint_states \(sensor_msgs/msg/JointState\) at log time "
                                 r"1.000 s: undecodable message \(JSONDecodeError")
    path = tmp_path / "fields.mcap"
    raw_file(path, [("/joint_states", "sensor_msgs/msg/JointState", "jsonschema", schema, "json",
                     [(NS, json.dumps({"header": {"stamp": {"sec": 1, "nanosec": 0}, "frame_id": ""},
                                       "names": ["a"], "position": [1.0]}).encode())])])
    assert_refused(capsys, path, r"fields.mcap: channel /joint_states \(sensor_msgs/msg/JointState\) at log time "
                                 r"1.000 s: message lacks the fields of sensor_msgs/msg/JointState \(KeyError: 'name'\)")


def test_no_usable_channel(tmp_path, capsys):
    path = tmp_path / "camera.mcap"
    raw_file(path, [("/camera", "sensor_msgs/msg/Image", "ros2msg", b"uint8[] data\n", "cdr", [(NS, b"\0\1\0\0")])])
    assert_refused(capsys, path, r"camera.mcap: no JointState, PoseStamped, Odometry or TFMessage channel "
                                 r"\(channels: /camera \(sensor_msgs/msg/Image, cdr\)\)")


def test_exact_duplicates_are_dropped_with_a_note(tmp_path, log):
    """A message recorded twice (same stamp, same values) is not an error: one copy is kept."""
    path = tmp_path / "dup.mcap"
    f = Ros2File(path)
    for k in range(30):
        ns = NS + k * 10_000_000
        for _ in range(2 if k == 7 else 1):
            f.write("/joint_states", "joint_state", joint_msg(ns, NAMES, [k] * 4, [0.5] * 4), ns)
    f.close()
    got = read_log(path)
    np.testing.assert_array_equal(got.joints.position[:, 0], np.arange(30))
    assert any("dropped 1 duplicate messages (same stamp and values), the first at 1.070 s" in n for n in got.notes)


def test_truncated_unchunked_file_says_what_it_kept(tmp_path, good, log):
    """An unchunked file cut short keeps its messages before the cut, and the note says so (it once
    said 'no intact messages before the cut' of a file whose first 4 s were all read)."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    plain = tmp_path / "plain.mcap"
    with open(good, "rb") as f, open(plain, "wb") as g:
        reader = make_reader(f)
        writer = Writer(g, use_chunking=False, compression=CompressionType.NONE)
        writer.start(profile="ros2", library="test")
        ids = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.id not in ids:
                sid = writer.register_schema(schema.name, schema.encoding, schema.data)
                ids[channel.id] = writer.register_channel(channel.topic, channel.message_encoding, sid)
            writer.add_message(ids[channel.id], message.log_time, message.data, message.publish_time)
        writer.finish()
    data = plain.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    got = read_log(cut, min_coverage=None)
    note = next(n for n in got.notes if "file truncated" in n)
    kept = len(got.joints.time) + len(got.pose.time)
    assert 0 < kept < len(log.joints.time) + len(log.pose.time)
    assert f"kept {kept} messages outside chunks up to log time" in note, note
