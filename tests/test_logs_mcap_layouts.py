"""MCAP layouts, zstd-compressed bags, CRCs and inspect's summary line, each on a real file.

Every file here is written by mcap's own writers: a reference ROS 2 log by
mcap-ros2-support's writer (the library encodes the CDR), and each layout variant by
``mcap.writer.Writer`` copying the reference's records with that variant's options, so the
variants differ from the reference only in layout. Broken files are those files with bytes
changed.
"""

from __future__ import annotations

import re
import shutil
import struct

import numpy as np
import pytest
import zstandard
from mcap.reader import make_reader
from mcap.writer import CompressionType, IndexType, Writer as McapWriter

from omnijax.cli import main
from omnijax.errors import LogError
from omnijax.logs import msgdefs, read_log, write_bag
from omnijax.logs.mcapfile import scan_path
from tests.logs_helpers import NAMES, Ros2File, joint_msg, make_log, pose_msg

TOPICS = {"joint_topic": "/joint_states", "pose_topic": "/pose"}
# bytes of messages per chunk: about 25 joint states, so each file has a dozen chunks,
# and each camera frame (larger) closes a chunk of its own
SMALL_CHUNKS = 4000
CAMERA_BYTES = 5000
JOINT_N, POSE_EVERY, CAMERA_EVERY = 120, 4, 40
MESSAGES = JOINT_N + JOINT_N // POSE_EVERY + 2 * (JOINT_N // CAMERA_EVERY)
DT_NS = 5_000_000

# The conformance generator's feature names (mcap's tests/conformance): ch chunked, cx chunk
# indexes, mx message indexes, st statistics, sum summary offsets, rch / rsh channels /
# schemas repeated in the summary, ax / mdx attachment / metadata indexes. Also: lz4 / none
# chunk compression (zstd otherwise), nocrc (no chunk and summary CRCs), dcrc (data section
# CRC). Not covered: conformance's "pad" (extra bytes in records), which mcap's writer cannot
# write.
FULL = "ch-cx-mx-st-sum-rch-rsh-ax-mdx"
LAYOUTS = [
    # unchunked
    "", "st", "sum", "rch-rsh", "st-sum-rch-rsh-ax-mdx", "st-sum-rch-rsh-ax-mdx-dcrc", "rch-st-nocrc",
    # chunked
    "ch", "ch-cx", "ch-mx", "ch-cx-mx", "ch-cx-rch-rsh", "ch-cx-st-sum-rch-rsh", "ch-cx-mx-rch", "ch-cx-mx-rsh",
    "ch-cx-mx-rch-rsh", "ch-mx-st-sum-rch-rsh-ax-mdx", "ch-st-sum-rch-rsh-lz4", FULL, f"{FULL}-lz4",
    f"{FULL}-none", f"{FULL}-nocrc", f"{FULL}-dcrc",
]


def writer_options(layout: str) -> dict:
    """mcap Writer keyword arguments for a layout name such as 'ch-cx-st'."""
    features = set(layout.split("-")) - {""}
    index = IndexType.NONE
    for token, flag in (("cx", IndexType.CHUNK), ("mx", IndexType.MESSAGE), ("ax", IndexType.ATTACHMENT),
                        ("mdx", IndexType.METADATA)):
        if token in features:
            index |= flag
    compression = {"lz4": CompressionType.LZ4, "none": CompressionType.NONE}
    return {"chunk_size": SMALL_CHUNKS, "use_chunking": "ch" in features, "index_types": index,
            "use_statistics": "st" in features, "use_summary_offsets": "sum" in features,
            "repeat_channels": "rch" in features, "repeat_schemas": "rsh" in features,
            "compression": next((compression[t] for t in features if t in compression), CompressionType.ZSTD),
            "enable_crcs": "nocrc" not in features, "enable_data_crcs": "dcrc" in features}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """A ROS 2 log: /joint_states at 200 Hz, /pose at 50 Hz, and bursts of /camera frames (a
    schema the reader does not know) that fill chunks of their own."""
    path = tmp_path_factory.mktemp("layouts") / "reference.mcap"
    rng = np.random.default_rng(7)
    f = Ros2File(path, chunk_size=SMALL_CHUNKS)
    camera = f.writer.register_msgdef("std_msgs/msg/String", "string data\n")
    for k in range(JOINT_N):
        t = 1_000_000 + k * DT_NS
        f.write("/joint_states", "joint_state", joint_msg(t, NAMES, rng.normal(0, 9, 4), rng.normal(0, 2, 4),
                                                          rng.normal(0, 1, 4)), t)
        if k % POSE_EVERY == 0:
            f.write("/pose", "pose_stamped", pose_msg(t + 1, *rng.normal(0, 2, 2), rng.uniform(-3, 3)), t + 1)
        if k % CAMERA_EVERY == CAMERA_EVERY - 1:
            for j in range(2):
                f.writer.write_message("/camera", camera, {"data": f"{k}:{j}".ljust(CAMERA_BYTES, "x")},
                                       log_time=t + 2 + j, publish_time=t + 2 + j)
    f.close()
    return path


@pytest.fixture(scope="module")
def expected(reference):
    """What the reference reads as: its payloads by topic, and read_log with and without a mapping."""
    return {"payloads": payloads(scan_path(reference)), "mapped": read_log(reference, **TOPICS),
            "auto": read_log(reference)}


def records(reference):
    """The reference's summary (schemas, channels) and its messages in file order."""
    with open(reference, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        messages = [m for _, _, m in reader.iter_messages(log_time_order=False)]
    assert len(messages) == MESSAGES
    return summary, messages


def write_layout(reference, path, layout: str):
    """The reference's schemas, channels and messages, in file order, written in ``layout``,
    with one attachment and one metadata record among the messages (as the conformance
    inputs have)."""
    summary, messages = records(reference)
    with open(path, "wb") as f:
        w = McapWriter(f, **writer_options(layout))
        w.start(profile="ros2", library="omnijax tests")
        for sid, s in sorted(summary.schemas.items()):
            assert w.register_schema(s.name, s.encoding, s.data) == sid
        for cid, c in sorted(summary.channels.items()):
            assert w.register_channel(c.topic, c.message_encoding, c.schema_id, c.metadata) == cid
        for k, m in enumerate(messages):
            if k == len(messages) // 2:
                w.add_attachment(m.log_time, m.log_time, "calibration.yaml", "text/yaml", b"wheel_radius: 0.05\n")
                w.add_metadata("robot", {"name": "testbot"})
            w.add_message(m.channel_id, m.log_time, m.data, m.publish_time, m.sequence)
        w.finish()
    return path


def payloads(scan) -> dict:
    """{topic: [(log time, payload bytes)]} of a scan, in log-time order."""
    out = {}
    for ch in scan.channels.values():
        rows = out.setdefault(ch.topic, [])
        for p in ch.pieces:
            buf = p.buffer.tobytes()
            rows += [(int(t), buf[a:a + b]) for t, a, b in zip(p.log_times, p.starts, p.lengths)]
    return {topic: sorted(rows) for topic, rows in out.items()}


def without_paths(notes) -> list:
    return [n.split(": ", 1)[1] for n in notes]


def assert_same_log(got, want):
    """Same samples, bit for bit, and the same notes but for the file name (and the notes that
    say a file was zstd-compressed, which only the compressed log has)."""
    for part in ("joints", "pose"):
        a, b = getattr(got, part), getattr(want, part)
        for field in ("time", "position", "velocity", "effort") if part == "joints" else ("time", "pose"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=f"{part}.{field}")
    assert got.joints.names == want.joints.names and got.joints.topic == want.joints.topic
    assert (got.pose.topic, got.pose.frame_id) == (want.pose.topic, want.pose.frame_id)
    compressed = [n for n in without_paths(got.notes) if n.startswith("zstd-compressed")]
    assert [n for n in without_paths(got.notes) if n not in compressed] == without_paths(want.notes)


def keep_known(topic, schema_name):  # what read_log keeps: channels a fit could use
    return msgdefs.kind_of(schema_name) is not None


def inspect(capsys, *argv):
    """Run `omnijax inspect`; returns (exit status, stdout, stderr lines)."""
    capsys.readouterr()
    status = main(["inspect", *map(str, argv)])
    out = capsys.readouterr()
    return status, out.out, out.err.strip().splitlines()


def summary_records(data: bytes):
    """[(opcode, record offset, body length)] of an MCAP's summary section."""
    foot = len(data) - 8 - 29
    pos = struct.unpack_from("<Q", data, foot + 9)[0]
    records = []
    while pos < foot:
        op, length = struct.unpack_from("<BQ", data, pos)
        records.append((op, pos, length))
        pos += 9 + length
    return records


# ------------------------------------------------------------------------------ layouts

@pytest.mark.parametrize("layout", LAYOUTS, ids=lambda v: v or "bare")
def test_every_layout_reads_the_same_messages(tmp_path, reference, expected, layout):
    path = write_layout(reference, tmp_path / "layout.mcap", layout)
    want = expected["payloads"]
    assert payloads(scan_path(path)) == want
    kept = scan_path(path, keep=keep_known)
    # The camera channel is listed, without its messages.
    assert kept.notes == [] and payloads(kept) == {"/joint_states": want["/joint_states"], "/pose": want["/pose"],
                                                   "/camera": []}
    # Camera-only chunks go unread only where the summary says for certain what they hold.
    features = set(layout.split("-"))
    assert (kept.chunks_skipped > 0) == ({"ch", "cx", "mx", "rch", "rsh"} <= features)
    assert_same_log(read_log(path, **TOPICS), expected["mapped"])
    assert_same_log(read_log(path), expected["auto"])


def test_channel_recorded_inside_a_camera_chunk(tmp_path, reference, expected):
    """A recorder writes a channel's records when its publisher appears: here /pose's schema
    and channel records land in a chunk whose messages are all camera frames. Without a
    summary that repeats them, that chunk must be read although it holds no kept message."""
    summary, messages = records(reference)
    by_topic = {c.topic: cid for cid, c in summary.channels.items()}
    pose, camera = by_topic["/pose"], by_topic["/camera"]
    # the second frame of the first burst: it fills a chunk of its own
    late = [k for k, m in enumerate(messages) if m.channel_id == camera][1]
    path = tmp_path / "late.mcap"
    with open(path, "wb") as f:
        w = McapWriter(f, **writer_options("ch-cx-mx"))
        w.start(profile="ros2", library="omnijax tests")
        ids = {}

        def register(cid):
            c = summary.channels[cid]
            s = summary.schemas[c.schema_id]
            ids[cid] = w.register_channel(c.topic, c.message_encoding, w.register_schema(s.name, s.encoding, s.data))

        for cid in sorted(set(summary.channels) - {pose}):
            register(cid)
        for k, m in enumerate(messages):
            if k == late:
                register(pose)
            if m.channel_id != pose or k > late:
                w.add_message(ids[m.channel_id], m.log_time, m.data, m.publish_time, m.sequence)
        w.finish()
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert any(set(ci.message_index_offsets) == {ids[camera]} for ci in chunks)
    got = read_log(path, **TOPICS, min_coverage=None)
    assert got.notes == ()
    want = expected["mapped"]
    after = want.pose.time > messages[late].log_time / 1e9
    np.testing.assert_array_equal(got.pose.time, want.pose.time[after])
    # x, y: the yaw is unwrapped from another first sample, so it may differ by turns
    np.testing.assert_array_equal(got.pose.pose[:, :2], want.pose.pose[after, :2])
    np.testing.assert_array_equal(got.joints.position, want.joints.position)


# ------------------------------------------------------------------------------ zstd-compressed bags

def compress_bag(bag, stream_block: int | None = None):
    """What rosbag2's compression_mode: file leaves: each split zstd-compressed whole, as
    NAME_N.mcap.zstd, the .mcap deleted, metadata.yaml listing the compressed names.
    stream_block: flush a zstd block every that many input bytes (a streaming compressor)."""
    for f in sorted(bag.glob("*.mcap")):
        raw = f.read_bytes()
        if stream_block is None:
            packed = zstandard.ZstdCompressor().compress(raw)
        else:
            c = zstandard.ZstdCompressor().compressobj()
            packed = b"".join(c.compress(raw[k:k + stream_block]) + c.flush(zstandard.COMPRESSOBJ_FLUSH_BLOCK)
                              for k in range(0, len(raw), stream_block)) + c.flush()
        f.with_name(f.name + ".zstd").write_bytes(packed)
        f.unlink()
    meta = bag / "metadata.yaml"
    text = re.sub(r"(\S+\.mcap)$", r"\1.zstd", meta.read_text(), flags=re.MULTILINE)
    text = text.replace('compression_format: ""', "compression_format: zstd")
    meta.write_text(text.replace('compression_mode: ""', "compression_mode: FILE"))
    return bag


@pytest.fixture(scope="module")
def bag_log():
    return make_log(joint_n=400, pose_n=80)


def test_zstd_compressed_bag_reads_as_the_uncompressed_one(tmp_path, capsys, bag_log):
    plain = write_bag(tmp_path / "plain", bag_log, splits=2)
    packed = compress_bag(shutil.copytree(plain, tmp_path / "packed"))
    assert sorted(p.name for p in packed.iterdir()) == ["metadata.yaml", "plain_0.mcap.zstd", "plain_1.mcap.zstd"]
    assert "- plain_1.mcap.zstd" in (packed / "metadata.yaml").read_text()
    want = read_log(plain)
    got = read_log(packed)
    assert_same_log(got, want)
    assert sum("zstd-compressed" in n for n in got.notes) == 2  # the fit's notes say it too
    assert got.joints.time.size == 400 and got.pose.time.size == 80
    scan = scan_path(packed)
    assert scan.notes == [] and len(scan.info) == 2
    assert all(re.search(r"plain_\d.mcap.zstd: zstd-compressed .*decompressed its \d+ bytes to \d+", n)
               for n in scan.info)
    # One compressed file given directly, and the bag without metadata.yaml (split order by name).
    one = read_log(packed / "plain_0.mcap.zstd", **TOPICS, min_coverage=None)
    assert_same_log(one, read_log(plain / "plain_0.mcap", **TOPICS, min_coverage=None))
    (packed / "metadata.yaml").unlink()
    assert_same_log(read_log(packed), want)
    status, out, err = inspect(capsys, packed)
    assert status == 0 and err == []
    assert sum(line.startswith("note: ") and "zstd-compressed" in line for line in out.splitlines()) == 2


def test_corrupt_zstd_file_is_one_clear_error(tmp_path, capsys, bag_log):
    bag = compress_bag(write_bag(tmp_path / "bag", bag_log, splits=1))
    path = bag / "bag_0.mcap.zstd"
    data = bytearray(path.read_bytes())
    data[4:12] = bytes(8)  # the frame header
    path.write_bytes(bytes(data))
    with pytest.raises(LogError) as info:
        read_log(bag)
    message = str(info.value)
    assert "\n" not in message and message.startswith(f"{path}: zstd-compressed file that does not decompress: ")
    assert f"zstd -t {path}" in message
    status, out, err = inspect(capsys, bag)
    assert status == 2 and err == [f"omnijax inspect: error: {message}"]


def test_cut_zstd_file_keeps_what_decompresses(tmp_path, capsys, bag_log):
    bag = compress_bag(write_bag(tmp_path / "bag", bag_log, splits=1, chunk_size=4000), stream_block=4096)
    path = bag / "bag_0.mcap.zstd"
    data = path.read_bytes()
    path.write_bytes(data[:len(data) * 2 // 3])
    got = read_log(bag, max_gap_s=None, min_coverage=None)
    cut = next(n for n in got.notes if "zstd stream is cut short" in n)
    assert cut.startswith(f"{path}: the zstd stream is cut short at byte {len(data) * 2 // 3} ")
    assert any(n.startswith(f"{path}: file truncated at byte ") for n in got.notes)
    n = got.joints.time.size
    assert 0 < n < 400
    np.testing.assert_array_equal(got.joints.position, bag_log.joints.position[:n])
    with pytest.raises(LogError, match="zstd stream is cut short.*strict: damaged files are refused"):
        read_log(bag, strict=True)
    status, out, err = inspect(capsys, bag)
    assert status == 2 and len(err) == 1 and err[0].startswith(f"omnijax inspect: error: {cut}")


def test_empty_directory_still_says_so(tmp_path):
    (tmp_path / "bag").mkdir()
    with pytest.raises(LogError, match=r"bag: a directory without .mcap files \(nor .mcap.zstd ones"):
        read_log(tmp_path / "bag")


# ------------------------------------------------------------------------------ CRCs

def flip_pose_x(reference, path, which: int = 10) -> float:
    """Flip the lowest bit of pose message ``which``'s x in the file; returns the x written."""
    with open(reference, "rb") as f:
        poses = [m for _, c, m in make_reader(f).iter_messages() if c.topic == "/pose"]
    data = bytearray(path.read_bytes())
    x = read_log(reference, **TOPICS).pose.pose[which, 0]  # the reader's x: the bytes to find
    payload = data.index(poses[which].data)
    at = payload + poses[which].data.index(struct.pack("<d", x))
    data[at] ^= 0x01
    path.write_bytes(bytes(data))
    return x


def test_data_section_crc_catches_damage_outside_chunks(tmp_path, capsys, reference, expected):
    path = write_layout(reference, tmp_path / "unchunked.mcap", "st-sum-rch-rsh-dcrc")
    assert read_log(path, **TOPICS).notes == ()  # intact: the CRC checks
    x = flip_pose_x(reference, path)
    got = read_log(path, **TOPICS)
    assert len(got.notes) == 1
    assert re.fullmatch(rf"{re.escape(str(path))}: data section CRC mismatch \(DataEnd says 0x[0-9a-f]{{8}}, "
                        r"computed 0x[0-9a-f]{8}\): the file has no chunks, so the damaged record \(one of its "
                        rf"{MESSAGES} messages, or a schema or channel record\) cannot be located; kept every message "
                        r"as read", got.notes[0]), got.notes[0]
    want = expected["mapped"]
    changed = got.pose.pose[:, 0] != want.pose.pose[:, 0]
    assert changed.sum() == 1 and got.pose.pose[10, 0] != x  # the damage is kept, and said
    np.testing.assert_array_equal(got.joints.position, want.joints.position)
    with pytest.raises(LogError, match="data section CRC mismatch.*strict: damaged files are refused"):
        read_log(path, **TOPICS, strict=True)
    status, _, err = inspect(capsys, path)
    assert status == 2 and err == [f"omnijax inspect: error: {got.notes[0]}; --allow-damage reads the intact part"]


def test_summary_crc_catches_damaged_statistics(tmp_path, capsys, reference, expected):
    path = write_layout(reference, tmp_path / "full.mcap", FULL)
    data = bytearray(path.read_bytes())
    _, stats, _ = next(r for r in summary_records(bytes(data)) if r[0] == 0x0B)  # Statistics
    data[stats + 9] ^= 0x01  # message_count
    path.write_bytes(bytes(data))
    got = read_log(path, **TOPICS)
    assert len(got.notes) == 1 and got.notes[0].startswith(f"{path}: summary section CRC mismatch (Footer says ")
    assert got.notes[0].endswith("its statistics and indexes are damaged and were not used; messages read from "
                                 "the data section, intact")
    want = expected["mapped"]
    np.testing.assert_array_equal(got.joints.position, want.joints.position)
    np.testing.assert_array_equal(got.pose.pose, want.pose.pose)
    status, out, err = inspect(capsys, path, "--allow-damage", "--json")
    assert status == 0
    assert '"summary_section": "summary section damaged"' in out and '"source": "scan"' in out


def test_damaged_chunk_index_cannot_drop_chunks(tmp_path, reference, expected):
    """A chunk index whose channel ids were changed to the camera's would have its chunk
    skipped unread: the summary CRC tells, and the chunk is read."""
    path = write_layout(reference, tmp_path / "full.mcap", FULL)
    data = bytearray(path.read_bytes())
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    camera = next(cid for cid, c in summary.channels.items() if c.topic == "/camera")
    ci = next(i for i in summary.chunk_indexes if len(i.message_index_offsets) == 2 and camera not in
              i.message_index_offsets)
    at = next(pos for op, pos, _ in summary_records(bytes(data))
              if op == 0x08 and struct.unpack_from("<Q", data, pos + 9 + 16)[0] == ci.chunk_start_offset)
    entries = at + 9 + 8 + 8 + 8 + 8 + 4  # times, chunk offset, chunk length, map byte length
    for k in range(2):  # (u16 channel id, u64 offset) pairs
        struct.pack_into("<H", data, entries + 10 * k, camera)
    path.write_bytes(bytes(data))
    got = read_log(path, **TOPICS)
    assert any("summary section CRC mismatch" in n for n in got.notes)
    want = expected["mapped"]
    np.testing.assert_array_equal(got.joints.time, want.joints.time)
    np.testing.assert_array_equal(got.pose.time, want.pose.time)


def test_attachment_crc(tmp_path, reference, expected):
    path = write_layout(reference, tmp_path / "full.mcap", FULL)
    data = bytearray(path.read_bytes())
    at = data.index(b"wheel_radius: 0.05")
    data[at] ^= 0x20
    path.write_bytes(bytes(data))
    got = read_log(path, **TOPICS)
    assert len(got.notes) == 1 and re.fullmatch(
        rf"{re.escape(str(path))}: attachment 'calibration.yaml' at byte \d+ is damaged \(CRC 0x[0-9a-f]{{8}}, "
        r"expected 0x[0-9a-f]{8}\): attachments are not read; messages intact", got.notes[0]), got.notes
    np.testing.assert_array_equal(got.joints.position, expected["mapped"].joints.position)


# ------------------------------------------------------------------------------ inspect's summary line

@pytest.mark.parametrize("layout, source", [
    ("", "from a scan: no summary section"),
    ("rch-rsh", "from a scan: summary section without statistics"),
    ("ch-cx-mx-rch-rsh", "from a scan: summary section without statistics"),
    ("ch-mx-rch-rsh", "from a scan: summary section without statistics or chunk indexes"),
    ("ch-mx-st-rch-rsh", "summary section without chunk indexes + scan"),
    (FULL, "summary section + scan"),
])
def test_inspect_says_what_the_summary_lacks(tmp_path, capsys, reference, layout, source):
    path = write_layout(reference, tmp_path / "x.mcap", layout)
    status, out, err = inspect(capsys, path)
    assert status == 0 and err == []
    assert out.splitlines()[0].endswith(f"3 channels, {MESSAGES} messages ({source})")
