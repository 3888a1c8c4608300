"""Low-level MCAP scanning: every intact message's bytes, by channel, from a file or a bag.

The scanner walks the file's records itself (the record contents are parsed with the mcap
library's record classes), so that it can keep going where mcap's readers stop: a chunk
whose CRC or decompression fails is skipped and reported; a file cut short keeps every
chunk before the cut and says what time range was lost; a broken record framing is
skipped over with the chunk index of an intact summary section. Every CRC the file carries
is checked (chunks, attachments, the data section in DataEnd, the summary section in the
Footer); a mismatch the scanner cannot pin on one chunk keeps the data and says so. Any
layout the format allows reads the same (chunked or not, with or without message or chunk
indexes, statistics, summary offsets or repeated records), and a whole-file zstd-compressed
MCAP (rosbag2's ``compression_mode: file``, ``NAME_0.mcap.zstd``) is decompressed into a
temporary file first. Messages are not decoded here: each channel gets :class:`Piece` s,
the decompressed chunk bytes and the offsets and log times of its messages, for the
columnar decoders in :mod:`omnijax.logs.decode`.
"""

from __future__ import annotations

import dataclasses
import mmap
import os
import re
import struct
import tempfile
import zlib
from io import BytesIO
from pathlib import Path

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.records import Channel, ChunkIndex, Schema

from omnijax.errors import LogError
from omnijax.logs.cdr import gather_rows

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_CHUNK_INDEX, OP_ATTACHMENT, OP_DATA_END, OP_MAX_KNOWN = 0x08, 0x09, 0x0F, 0x0F
ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"
# A compressed file is decompressed in reads of this size into a temporary file, not into
# memory: a rosbag2 split is often several GB.
ZSTD_READ_BYTES = 1 << 22
_U64 = struct.Struct("<Q")
_U32 = struct.Struct("<I")
# Footer body: summary_start u64, summary_offset_start u64, summary_crc u32.
_FOOTER_BODY = struct.Struct("<QQI")
_FOOTER_RECORD = 9 + _FOOTER_BODY.size
_CHUNK_HEAD = struct.Struct("<QQQI")
_NS = 1e9


@dataclasses.dataclass
class Piece:
    """The messages of one channel inside one decompressed chunk.

    Attributes:
        buffer: (B,) uint8, the chunk's decompressed records (shared by its channels).
        starts: (n,) int64, byte offset of each message's payload in ``buffer``.
        lengths: (n,) int64, payload lengths in bytes.
        log_times: (n,) int64, log times in ns.
    """

    buffer: np.ndarray
    starts: np.ndarray
    lengths: np.ndarray
    log_times: np.ndarray


@dataclasses.dataclass
class ChannelData:
    """One channel (merged over a bag's files by topic, schema and encoding)."""

    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    metadata: dict
    pieces: list = dataclasses.field(default_factory=list)

    @property
    def count(self) -> int:
        """Number of messages."""
        return int(sum(len(p.starts) for p in self.pieces))

    def log_times(self) -> np.ndarray:
        """(n,) int64 log times in ns, in file order."""
        if not self.pieces:
            return np.zeros(0, np.int64)
        return np.concatenate([p.log_times for p in self.pieces])


@dataclasses.dataclass
class Scan:
    """What a scan found: channels (keyed by (topic, schema name, message encoding)) and notes.

    Attributes:
        lost: [(start_ns, end_ns)] log-time ranges of messages known to be lost (corrupt
            chunks; a truncated tail runs to +inf).
        files: the MCAP files read, in order.
        profiles: the header profile of each file.
        summary: whether every file had an intact summary section (False also for a
            summary whose CRC does not match: its counts and indexes are not used).
        chunks_skipped: chunks not decompressed because they hold no kept channel.
        chunks: chunk records found (intact or not).
        info: what is worth saying about the files but is no damage (a zstd-compressed
            file), unlike ``notes``, which a strict read refuses.
    """

    path: str
    channels: dict
    notes: list
    lost: list
    files: list
    profiles: list
    summary: bool
    chunks_skipped: int = 0
    chunks: int = 0
    info: list = dataclasses.field(default_factory=list)


def _gather(buffer: np.ndarray, positions: np.ndarray, width: int, dtype: str) -> np.ndarray:
    return np.ascontiguousarray(gather_rows(buffer, positions, width)).view(dtype).ravel()


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=max(size, 1))
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    if compression == "":
        return bytes(data)
    raise ValueError(f"unsupported compression {compression!r}")


def _read_with(cls, body) -> object:
    return cls.read(ReadDataStream(BytesIO(bytes(body))))


@dataclasses.dataclass
class _SummaryIndex:
    chunk_offsets: list      # sorted chunk start offsets
    chunk_channels: dict     # chunk start offset -> set of channel ids with messages in it (empty: unknown)
    channels: dict           # id -> Channel
    schemas: dict            # id -> Schema


def _footer(data):
    """(footer offset, summary_start, summary_offset_start, summary_crc) from the file's tail, or None."""
    n = len(data)
    foot = n - 8 - _FOOTER_RECORD
    if n < 8 + 8 + _FOOTER_RECORD or data[n - 8:n] != MAGIC or data[foot] != OP_FOOTER:
        return None
    return (foot, *_FOOTER_BODY.unpack_from(data, foot + 9))


def _summary_crc_mismatch(data, foot: int, summary_start: int, crc: int):
    """(expected, computed) when the Footer's summary CRC does not match, else None.

    The CRC runs from the summary section's first byte (the Footer's own, without a summary)
    through the Footer's summary_offset_start field; 0 means none was computed.
    """
    if not crc:
        return None
    start = summary_start if 0 < summary_start <= foot else foot
    actual = zlib.crc32(memoryview(data)[start:foot + 9 + 16])
    return None if actual == crc else (crc, actual)


def _summary_index(data) -> _SummaryIndex | None:
    """The chunk index, channels and schemas of an intact summary section (None without one).

    A summary whose CRC does not match is not used: a damaged chunk index could make the
    scanner skip chunks that hold kept channels.
    """
    footer = _footer(data)
    if footer is None:
        return None
    foot, summary_start, _, crc = footer
    if not 8 < summary_start < foot or _summary_crc_mismatch(data, foot, summary_start, crc):
        return None
    index = _SummaryIndex([], {}, {}, {})
    pos = summary_start
    try:
        while pos + 9 <= foot:
            op = data[pos]
            length = _U64.unpack_from(data, pos + 1)[0]
            body = data[pos + 9:pos + 9 + length]
            if op == OP_CHUNK_INDEX:
                ci = _read_with(ChunkIndex, body)
                index.chunk_offsets.append(ci.chunk_start_offset)
                index.chunk_channels[ci.chunk_start_offset] = set(ci.message_index_offsets)
            elif op == OP_CHANNEL:
                c = _read_with(Channel, body)
                index.channels[c.id] = c
            elif op == OP_SCHEMA:
                sc = _read_with(Schema, body)
                index.schemas[sc.id] = sc
            pos += 9 + length
    except Exception:  # a damaged summary: use what was read
        pass
    index.chunk_offsets.sort()
    return index


def _attachment_crc_mismatch(body) -> tuple[str, int, int] | None:
    """(name, expected, computed) for an Attachment record whose CRC does not match, else None.

    The CRC covers the record's fields before it (log time through data); 0 means none.
    """
    pos = 16
    names = []
    for _ in range(2):  # name, media type
        size = _U32.unpack_from(body, pos)[0]
        names.append(bytes(body[pos + 4:pos + 4 + size]).decode(errors="replace"))
        pos += 4 + size
    pos += 8 + _U64.unpack_from(body, pos)[0]
    if pos + 4 > len(body):
        raise ValueError("its fields overrun the record")
    crc = _U32.unpack_from(body, pos)[0]
    actual = zlib.crc32(body[:pos])
    return None if not crc or actual == crc else (names[0], crc, actual)


def _unzstd(path: Path, fh) -> tuple[object, int, str | None]:
    """Decompress a whole-file zstd MCAP into an unlinked temporary file: (mmap, size, problem).

    ``problem`` says where decompression stopped (a damaged or cut stream); what came out
    before it is returned, to be scanned as a truncated MCAP. Concatenated frames are read
    one after another, as ``zstd -d`` does.
    """
    import zstandard

    size = os.fstat(fh.fileno()).st_size
    decompressor = zstandard.ZstdDecompressor()
    problem, start = None, 0
    try:
        out = tempfile.TemporaryFile(prefix="omnijax-", suffix=".mcap")
    except OSError as error:
        raise LogError(f"{path}: zstd-compressed; cannot create a temporary file to decompress it into "
                       f"({error.strerror}): decompress it first with `zstd -d {path}`") from None
    with out:
        obj, fed = decompressor.decompressobj(), False
        try:
            fh.seek(0)
            while block := fh.read(ZSTD_READ_BYTES):
                while block:
                    fed = True
                    out.write(obj.decompress(block))
                    if not obj.eof:
                        break
                    # A frame ended inside this read: the rest is the next frame.
                    block, obj, fed = obj.unused_data, decompressor.decompressobj(), False
                start = fh.tell()
            if fed:
                problem = f"the zstd stream is cut short at byte {size} (its last frame is incomplete)"
        except zstandard.ZstdError as error:
            problem = f"zstd decompression failed in compressed bytes {start} to {fh.tell()} of {size} ({error})"
        except OSError as error:
            raise LogError(f"{path}: zstd-compressed; decompressing it into a temporary file failed "
                           f"({error.strerror}): decompress it first with `zstd -d {path}`") from None
        n = out.tell()
        if n == 0:
            why = problem or "the stream holds no data"
            raise LogError(f"{path}: zstd-compressed file that does not decompress: {why}; no data "
                           f"(`zstd -t {path}` tests the file)")
        out.flush()
        data = mmap.mmap(out.fileno(), 0, access=mmap.ACCESS_READ)
    return data, n, problem


def _fmt(ns) -> str:
    return f"{ns / _NS:.3f} s"


def scan_file(path, *, scan: Scan | None = None, keep=None) -> Scan:
    """Scan one MCAP file (adding to ``scan`` when given, for a bag's files).

    Arguments:
        path: the .mcap file (memory-mapped, not read into memory), or a whole-file
            zstd-compressed one (``.mcap.zstd``, recognised by the zstd magic).
        scan: a Scan to add to (a bag's earlier files).
        keep: None (every channel's messages) or a predicate ``keep(topic, schema_name)``:
            other channels' messages are dropped, and chunks that an intact summary says
            hold none of the kept channels are not even decompressed (camera topics).

    Raises LogError for a file that is empty or not MCAP; damage inside becomes notes.
    """
    path = Path(path)
    problem = None
    try:
        with open(path, "rb") as fh:
            size = n = os.fstat(fh.fileno()).st_size
            compressed = fh.read(len(ZSTD_MAGIC)) == ZSTD_MAGIC
            if compressed:
                data, n, problem = _unzstd(path, fh)
            else:
                data = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) if n else b""
    except FileNotFoundError:
        raise LogError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise LogError(f"{path}: is a directory without .mcap files") from None
    if scan is None:
        scan = Scan(str(path), {}, [], [], [], [], True)
    scan.files.append(str(path))
    if n == 0:
        raise LogError(f"{path}: empty file (0 bytes), not an MCAP log")
    what = "zstd-compressed file whose content is not MCAP" if compressed else "not an MCAP file"
    if data[:8] != MAGIC:
        if n < 8 and MAGIC.startswith(data):
            raise LogError(f"{path}: file truncated to {n} bytes, inside the MCAP magic; no data")
        raise LogError(f"{path}: {what} (starts with {data[:8]!r}, expected the MCAP magic {MAGIC!r})")
    if compressed:
        scan.info.append(f"{path}: zstd-compressed (rosbag2 compression_mode: file): decompressed its {size} "
                         f"bytes to {n} in a temporary file; byte offsets in notes on it count decompressed bytes")
    if problem is not None:
        scan.notes.append(f"{path}: {problem}: kept the {n} bytes decompressed before it")
    notes_before = len(scan.notes)

    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    per_channel: dict[int, list[Piece]] = {}
    file_view = np.frombuffer(data, np.uint8)
    loose: list[int] = []  # messages outside chunks
    chunks_ok = skipped = chunks_here = 0
    last_ns = None
    profile = ""
    data_end = False
    footer = False
    resync = None
    index = _summary_index(data) if keep is not None else None
    if index is not None:
        channels.update(index.channels)
        schemas.update(index.schemas)

    def wanted(cid: int) -> bool:
        c = channels.get(cid)
        if keep is None or c is None:
            return True
        sc = schemas.get(c.schema_id)
        return bool(keep(c.topic, sc.name if sc else ""))

    def skippable(chunk_pos: int) -> bool:
        # Only on what the summary says for certain: a chunk index without message index
        # offsets (a file written without message indexes) lists no channels, and a channel
        # or schema the summary does not repeat is unknown; such chunks are read.
        ids = index.chunk_channels.get(chunk_pos) if index is not None else None
        if not ids:
            return False
        for cid in ids:
            c = index.channels.get(cid)
            if c is None or (c.schema_id and c.schema_id not in index.schemas) or wanted(cid):
                return False
        return True

    def add_messages(buffer: np.ndarray, record_starts: list[int]) -> None:
        nonlocal last_ns
        if not record_starts:
            return
        p = np.asarray(record_starts, np.int64)
        lengths = _gather(buffer, p + 1, 8, "<u8").astype(np.int64)
        channel_ids = _gather(buffer, p + 9, 2, "<u2")
        log_times = _gather(buffer, p + 15, 8, "<u8").astype(np.int64)
        starts, sizes = p + 31, lengths - 22
        last_ns = int(log_times.max()) if last_ns is None else max(last_ns, int(log_times.max()))
        ids = [int(c) for c in np.unique(channel_ids) if wanted(int(c))]
        if not ids:
            return
        kept = np.isin(channel_ids, ids)
        if kept.any() and sizes[kept].sum() < buffer.shape[0] // 2 and buffer is not file_view:
            # Mostly other channels' bytes (images): copy the kept payloads out, free the rest.
            view = memoryview(buffer)
            idx = np.flatnonzero(kept)
            blob = b"".join(view[int(a):int(a) + int(b)] for a, b in zip(starts[idx], sizes[idx]))
            buffer = np.frombuffer(blob, np.uint8)
            starts = starts.copy()
            starts[idx] = np.concatenate([[0], np.cumsum(sizes[idx])[:-1]])
        for cid in ids:
            m = channel_ids == cid
            per_channel.setdefault(cid, []).append(Piece(buffer, starts[m], sizes[m], log_times[m]))

    def walk_chunk(raw: bytes) -> list[int]:
        starts, pos, end = [], 0, len(raw)
        unpack = _U64.unpack_from
        while pos < end:
            if pos + 9 > end:
                raise ValueError(f"record header cut at byte {pos} of {end}")
            op = raw[pos]
            length = unpack(raw, pos + 1)[0]
            stop = pos + 9 + length
            if stop > end:
                raise ValueError(f"record at byte {pos} overruns the chunk")
            if op == OP_MESSAGE:
                if length < 22:
                    raise ValueError(f"message record at byte {pos} too short")
                starts.append(pos)
            elif op == OP_SCHEMA:
                s = _read_with(Schema, raw[pos + 9:stop])
                schemas[s.id] = s
            elif op == OP_CHANNEL:
                c = _read_with(Channel, raw[pos + 9:stop])
                channels[c.id] = c
            elif op == 0 or OP_MAX_KNOWN < op < 0x80:
                raise ValueError(f"unknown record opcode {op:#x} at byte {pos}")
            pos = stop
        return starts

    def cut_short(head) -> None:
        # Messages outside chunks are gathered after the walk: count them (and their last
        # log time) here, or the note would say nothing before the cut was kept.
        last = last_ns
        if loose:
            times = _gather(file_view, np.asarray(loose, np.int64) + 15, 8, "<u8")
            last = int(times.max()) if last is None else max(last, int(times.max()))
        _truncated(scan, path, n, pos, head, chunks_ok, last, data_end, loose_count=len(loose))

    pos = 8
    while True:
        if pos == n:
            if not footer:
                cut_short(None)
            break
        if pos + 9 > n:
            cut_short(None)
            break
        op = data[pos]
        length = _U64.unpack_from(data, pos + 1)[0]
        stop = pos + 9 + length
        bad_framing = (op == 0 or OP_MAX_KNOWN < op < 0x80) or (stop > n and data[-8:] == MAGIC and not data_end)
        if bad_framing:
            # Damaged record header: jump to the next chunk an intact summary lists.
            if resync is None:
                summary = index if index is not None else _summary_index(data)
                resync = summary.chunk_offsets if summary is not None else []
            nxt = next((o for o in resync if o > pos), None)
            scan.notes.append(f"{path}: damaged record at byte {pos} (opcode {op:#x}, length {length}): "
                              + (f"skipped to the next indexed chunk at byte {nxt}" if nxt else
                                 "no index to resume from; the rest of the file is lost")
                              + (f", after log time {_fmt(last_ns)}" if last_ns is not None else ""))
            resume = float("inf") if nxt is None else _CHUNK_HEAD.unpack_from(data, nxt + 9)[0]
            scan.lost.append((last_ns if last_ns is not None else 0, resume))
            if nxt is None:
                break
            pos = nxt
            continue
        if stop > n:
            head = None
            if op == OP_CHUNK and pos + 9 + _CHUNK_HEAD.size <= n:
                head = _CHUNK_HEAD.unpack_from(data, pos + 9)[:2]
            cut_short(head)
            break
        if op == OP_CHUNK:
            chunks_here += 1
        if op == OP_CHUNK and skippable(pos):
            skipped += 1  # none of the kept channels: not decompressed
            pos = stop
            continue
        if op == OP_CHUNK:
            body = memoryview(data)[pos + 9:stop]
            t0, t1, usize, crc = _CHUNK_HEAD.unpack_from(body, 0)
            try:
                clen = struct.unpack_from("<I", body, _CHUNK_HEAD.size)[0]
                compression = bytes(body[_CHUNK_HEAD.size + 4:_CHUNK_HEAD.size + 4 + clen]).decode()
                rec_off = _CHUNK_HEAD.size + 4 + clen
                rlen = _U64.unpack_from(body, rec_off)[0]
                payload = body[rec_off + 8:rec_off + 8 + rlen]
                if len(payload) != rlen:
                    raise ValueError("records length overruns the chunk")
                raw = _decompress(compression, payload, usize)
                if len(raw) != usize:
                    raise ValueError(f"decompressed to {len(raw)} bytes, header says {usize}")
                if crc and zlib.crc32(raw) != crc:
                    raise ValueError("CRC mismatch")
                starts = walk_chunk(raw)
            except Exception as error:  # zstd/lz4 errors have no common base class
                scan.notes.append(f"{path}: corrupt chunk at byte {pos} ({error}): skipped its messages, "
                                  f"log time {_fmt(t0)} to {_fmt(t1)} lost")
                scan.lost.append((int(t0), int(t1)))
            else:
                chunks_ok += 1
                add_messages(np.frombuffer(raw, np.uint8), starts)
        elif op == OP_MESSAGE:
            loose.append(pos)
        elif op == OP_SCHEMA:
            s = _read_with(Schema, data[pos + 9:stop])
            schemas.setdefault(s.id, s)
        elif op == OP_CHANNEL:
            c = _read_with(Channel, data[pos + 9:stop])
            channels.setdefault(c.id, c)
        elif op == OP_HEADER:
            try:
                profile = ReadDataStream(BytesIO(data[pos + 9:stop])).read_prefixed_string()
            except Exception:
                profile = ""
        elif op == OP_ATTACHMENT:
            try:
                bad = _attachment_crc_mismatch(memoryview(data)[pos + 9:stop])
                why = None if bad is None else f"CRC {bad[2]:#010x}, expected {bad[1]:#010x}"
                name = "" if bad is None else f" {bad[0]!r}"
            except (struct.error, ValueError):
                why, name = "its fields overrun the record", ""
            if why is not None:
                scan.notes.append(f"{path}: attachment{name} at byte {pos} is damaged ({why}): attachments are "
                                  "not read; messages intact")
        elif op == OP_DATA_END:
            data_end = True
            crc = _U32.unpack_from(data, pos + 9)[0] if length >= 4 else 0
            # Not checked when chunks were skipped: it would read every skipped byte, and a
            # mismatch could come from messages the caller does not want. Damage already
            # noted in this file accounts for a mismatch.
            if crc and not skipped and len(scan.notes) == notes_before:
                actual = zlib.crc32(memoryview(data)[:pos])
                if actual != crc:
                    where = (f"every chunk checks, so a record outside them ({len(loose)} messages outside "
                             "chunks, schema or channel records, chunk headers, message indexes)" if chunks_here
                             else f"the file has no chunks, so the damaged record (one of its {len(loose)} "
                             "messages, or a schema or channel record)")
                    scan.notes.append(f"{path}: data section CRC mismatch (DataEnd says {crc:#010x}, computed "
                                      f"{actual:#010x}): {where} cannot be located; kept every message as read")
        elif op == OP_FOOTER:
            footer = True
            summary_start = _U64.unpack_from(data, pos + 9)[0] if length >= _FOOTER_BODY.size else 0
            crc = _U32.unpack_from(data, pos + 25)[0] if length >= _FOOTER_BODY.size else 0
            bad = _summary_crc_mismatch(data, pos, summary_start, crc)
            if bad is not None:
                scan.notes.append(f"{path}: summary section CRC mismatch (Footer says {bad[0]:#010x}, computed "
                                  f"{bad[1]:#010x}): its statistics and indexes are damaged and were not used; "
                                  "messages read from the data section, intact")
                scan.summary = False
            if data[stop:stop + 8] != MAGIC:
                scan.notes.append(f"{path}: the closing MCAP magic is missing or damaged (data intact)")
            break
        pos = stop

    add_messages(file_view, loose)
    scan.chunks_skipped += skipped
    scan.chunks += chunks_here
    scan.profiles.append(profile)
    scan.summary = scan.summary and data_end and footer
    for cid, pieces in per_channel.items():
        c = channels.get(cid)
        if c is None:
            count = sum(len(p.starts) for p in pieces)
            scan.notes.append(f"{path}: {count} messages on channel id {cid}, which has no channel record: skipped")
            continue
        s = schemas.get(c.schema_id)
        key = (c.topic, s.name if s else "", c.message_encoding)
        entry = scan.channels.get(key)
        if entry is None:
            entry = scan.channels[key] = ChannelData(
                c.topic, c.message_encoding, s.name if s else "", s.encoding if s else "",
                bytes(s.data) if s else b"", dict(c.metadata))
        entry.pieces.extend(pieces)
    # Channels without messages still show up (inspect lists them; a fit says "no messages").
    for c in channels.values():
        s = schemas.get(c.schema_id)
        key = (c.topic, s.name if s else "", c.message_encoding)
        if key not in scan.channels:
            scan.channels[key] = ChannelData(c.topic, c.message_encoding, s.name if s else "",
                                             s.encoding if s else "", bytes(s.data) if s else b"", dict(c.metadata))
    return scan


def _truncated(scan: Scan, path, n: int, pos: int, head, chunks_ok: int, last_ns, data_end: bool = False,
               loose_count: int = 0) -> None:
    if data_end:
        scan.notes.append(f"{path}: file truncated at byte {n}, inside the summary section after the data: "
                          "all messages intact")
        scan.summary = False
        return
    parts = ([f"{chunks_ok} intact chunks"] if chunks_ok or not loose_count else []) + (
        [f"{loose_count} messages outside chunks"] if loose_count else [])
    kept = (f"kept {' and '.join(parts)} up to log time {_fmt(last_ns)}" if last_ns is not None
            else "no intact messages before the cut")
    lost = ""
    if head is not None:
        lost = f"; the cut chunk held log time {_fmt(head[0])} to {_fmt(head[1])}"
    scan.notes.append(f"{path}: file truncated at byte {n} (record at byte {pos} incomplete): {kept}; "
                      f"everything after is lost{lost}")
    scan.lost.append((last_ns if last_ns is not None else 0, float("inf")))
    scan.summary = False


# rosbag2 names a split NAME_N.mcap, and NAME_N.mcap.zstd once compression_mode: file has
# compressed it (metadata.yaml then lists the compressed names).
_SPLIT_SUFFIXES = (".mcap", ".mcap.zstd")


def bag_files(directory: Path) -> list[Path]:
    """A rosbag2 bag's .mcap (or .mcap.zstd) files in order: metadata.yaml's relative_file_paths,
    else by split index."""
    meta = directory / "metadata.yaml"
    if meta.exists():
        names, inside = [], False
        for line in meta.read_text(errors="replace").splitlines():
            stripped = line.strip()
            if stripped.startswith("relative_file_paths:"):
                inside = True
                continue
            if inside:
                if stripped.startswith("- "):
                    names.append(stripped[2:].strip().strip("'\""))
                elif stripped:
                    break
        files = [directory / name for name in names if name.endswith(_SPLIT_SUFFIXES)]
        if files:
            missing = [str(f) for f in files if not f.exists()]
            if missing:
                raise LogError(f"{directory}: metadata.yaml lists files that are missing: {', '.join(missing)}")
            return files

    def split_index(p: Path):
        m = re.search(r"_(\d+)\.mcap(\.zstd)?$", p.name)
        return (int(m.group(1)) if m else -1, p.name)

    found = {p.name: p for p in directory.glob("*.mcap")}
    for p in directory.glob("*.mcap.zstd"):
        # Both: rosbag2 was compressing this split when it stopped; the .mcap is whole.
        found.setdefault(p.name[:-len(".zstd")], p)
    return sorted(found.values(), key=split_index)


def scan_path(path, keep=None) -> Scan:
    """Scan an MCAP file or a rosbag2 bag directory (its split files as one log); keep as :func:`scan_file`."""
    path = Path(path)
    if path.is_dir():
        files = bag_files(path)
        if not files:
            raise LogError(f"{path}: a directory without .mcap files (nor .mcap.zstd ones; not a rosbag2 MCAP bag)")
        scan = Scan(str(path), {}, [], [], [], [], True)
        for f in files:
            scan_file(f, scan=scan, keep=keep)
        return scan
    return scan_file(path, keep=keep)
