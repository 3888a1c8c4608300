"""Fuzz benchmark: ``omnijax fit`` on hundreds of damaged and absurd logs — no traceback, no hang,
no silent wrong number.

From the short sample (``data/omni3_short.mcap``, 15 s, 3 wheels) it writes, chunked (zstd,
16 KiB chunks) and unchunked (no chunks, the data-section CRC on):

- ``flip``: 1–8 random bytes XOR-ed with a random nonzero byte, anywhere after the magic;
- ``truncate``: the file cut at a random byte;
- ``absurd``: 1–3 samples of one random signal (a wheel's angle, speed or effort; the pose's
  x, y or yaw) set to a value no robot makes (±1e30, 3e196, 1e5 × the signal's peak, its sign
  flipped at the peak), written as a valid file.

Each file is fitted by ``omnijax fit --json --no-plots`` in a worker process (one process for
all, so JAX compiles once; a file that takes over ``--timeout`` s is a *hang*: the worker is
killed and restarted). Outcomes:

- ``refused``: exit 2 with one line on stderr (bad input said plainly);
- ``failed``: exit 1 or 3 with one line (the fit said it could not be trusted);
- ``recovered``: exit 0 with the reader's notes saying what was damaged or left out;
- ``clean``: exit 0 without a note (the damage hit nothing the fit reads, or nothing at all);
- ``traceback``: any other exception — a bug;
- ``hang``: over the timeout — a bug;
- ``silent_wrong``: exit 0 and some estimate more than 3 of its own standard errors from the
  clean file's fit — the worst bug. (With a note, an estimate that far off is ``recovered_off``:
  not silent, but counted.)

Prints one JSON document (counts per mutation and layout, every non-passing file) and writes
it to benchmarks/results/bench_fuzz.json.

    python benchmarks/bench_fuzz.py [--files 240] [--seed 0] [--timeout 180]
    python benchmarks/bench_fuzz.py --quick     # 24 files (≤ 2 min)
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import os
import platform
import select
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "data" / "omni3_short.mcap"
SPEC = ROOT / "fitting" / "omni3_short.toml"
MUTATIONS = ("flip", "truncate", "absurd")
LAYOUTS = ("chunked", "unchunked")
Z_LIMIT = 3.0  # the bar: no silent estimate further than 3 of its own standard errors


# ------------------------------------------------------------------------------ the worker

def worker() -> None:
    """Fit each path read from stdin; one JSON line per file on stdout (the protocol's channel)."""
    from omnijax.cli import main

    protocol = sys.stdout
    for line in sys.stdin:
        path, out = line.rstrip("\n").split("\t")
        stdout, stderr = io.StringIO(), io.StringIO()
        record = {"path": path}
        t = time.perf_counter()
        try:
            with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
                record["status"] = main(["fit", path, "--spec", str(SPEC), "--out", out, "--json", "--no-plots",
                                         "-q"])
        except BaseException:  # noqa: BLE001 - anything that escapes main is what this benchmark looks for
            record["status"] = None
            record["traceback"] = traceback.format_exc()
        record["seconds"] = time.perf_counter() - t
        record["stderr"] = [ln for ln in stderr.getvalue().splitlines() if ln.strip()]
        reports = [ln for ln in stdout.getvalue().splitlines() if ln.startswith("{")]
        if reports:
            body = json.loads(reports[-1])
            record["estimates"] = {p["name"]: [p["value"], p["standard_error"], p["identifiable"]]
                                   for p in body.get("parameters", [])}
            record["notes"] = body.get("log", {}).get("notes", [])
        protocol.write(json.dumps(record) + "\n")
        protocol.flush()


class Worker:
    """A worker process with a per-file timeout (killed and restarted after a hang)."""

    def __init__(self):
        self.process = None

    def start(self):
        self.process = subprocess.Popen([sys.executable, __file__, "--worker"], stdin=subprocess.PIPE,
                                        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, bufsize=1)

    def run(self, path: Path, out: Path, timeout: float) -> dict:
        if self.process is None or self.process.poll() is not None:
            self.start()
        self.process.stdin.write(f"{path}\t{out}\n")
        self.process.stdin.flush()
        ready, _, _ = select.select([self.process.stdout], [], [], timeout)
        line = self.process.stdout.readline() if ready else ""
        if not line:
            self.process.kill()
            self.process.wait()
            self.process = None
            return {"path": str(path), "status": "hang" if not ready else "died"}
        return json.loads(line)

    def close(self):
        if self.process is not None and self.process.poll() is None:
            self.process.stdin.close()
            self.process.wait(timeout=60)


# ------------------------------------------------------------------------------ the corpus

def _rewrite(src: Path, dst: Path, chunked: bool) -> None:
    """Copy an MCAP message by message with mcap's Writer, chunked (zstd) or not (data CRC on)."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        writer = Writer(g, chunk_size=16 * 1024, compression=CompressionType.ZSTD if chunked else CompressionType.NONE,
                        use_chunking=chunked, enable_data_crcs=True)
        writer.start(profile=reader.get_header().profile, library="bench_fuzz")
        schemas, channels = {}, {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding,
                                                               schemas[schema.id], dict(channel.metadata))
            writer.add_message(channels[channel.id], message.log_time, message.data, message.publish_time,
                               message.sequence)
        writer.finish()


def _absurd(log, rng):
    """The log with 1-3 samples of one signal replaced by a value no robot makes; (log, what)."""
    j, p = log.joints, log.pose
    fields = [("joints", "position"), ("joints", "velocity"), ("joints", "effort"), ("pose", "pose")]
    part, field = fields[rng.integers(len(fields))]
    holder = getattr(log, part)
    values = getattr(holder, field).copy()
    column = int(rng.integers(values.shape[1]))
    peak = float(np.max(np.abs(values[:, column])))
    kind = ["1e30", "-1e30", "3e196", "1e5 peak", "sign flip at peak"][rng.integers(5)]
    rows = rng.choice(len(values), size=int(rng.integers(1, 4)), replace=False)
    if kind == "sign flip at peak":
        rows = np.array([int(np.argmax(np.abs(values[:, column])))])
        values[rows, column] *= -1.0
    else:
        values[rows, column] = {"1e30": 1e30, "-1e30": -1e30, "3e196": 3e196, "1e5 peak": 1e5 * peak}[kind]
    changed = dataclasses.replace(holder, **{field: values})
    return dataclasses.replace(log, **{part: changed}), f"{part}.{field}[{column}] rows {rows.tolist()}: {kind}"


def make_corpus(folder: Path, files: int, seed: int) -> list[dict]:
    """Write ``files`` mutated logs (mutations × layouts in turn); returns their descriptions."""
    from omnijax.identify import load_spec
    from omnijax.logs import read_log, write_log

    rng = np.random.default_rng(seed)
    bases = {}
    for layout in LAYOUTS:
        bases[layout] = folder / f"base_{layout}.mcap"
        _rewrite(SAMPLE, bases[layout], layout == "chunked")
    clean_log = read_log(SAMPLE, load_spec(SPEC).mapping)
    corpus = []
    for k in range(files):
        mutation, layout = MUTATIONS[k % 3], LAYOUTS[(k // 3) % 2]
        path = folder / f"{k:04d}_{mutation}_{layout}.mcap"
        data = bytearray(bases[layout].read_bytes())
        if mutation == "flip":
            where = rng.integers(8, len(data), size=int(rng.integers(1, 9)))
            for i in where:
                data[i] ^= int(rng.integers(1, 256))
            path.write_bytes(bytes(data))
            what = f"bytes {sorted(where.tolist())} of {len(data)}"
        elif mutation == "truncate":
            cut = int(rng.integers(1, len(data)))
            path.write_bytes(bytes(data[:cut]))
            what = f"cut at byte {cut} of {len(data)}"
        else:
            log, what = _absurd(clean_log, rng)
            plain = folder / f"{k:04d}_plain.mcap"
            write_log(plain, log)
            _rewrite(plain, path, layout == "chunked")
            plain.unlink()
        corpus.append({"path": str(path), "mutation": mutation, "layout": layout, "what": what})
    return corpus, bases


# ------------------------------------------------------------------------------ judging

def judge(record: dict, clean: dict) -> tuple[str, str]:
    """(outcome, reason) of one file's fit against the clean fit."""
    status = record.get("status")
    if status in ("hang", "died"):
        return status, ""
    if status is None:
        return "traceback", record.get("traceback", "").strip().splitlines()[-1]
    errors = [ln for ln in record.get("stderr", []) if ": error: " in ln]
    if status in (2, 1, 3):
        if len(errors) != 1:
            return "traceback", f"exit {status} with {len(errors)} error lines"
        return ("refused" if status == 2 else "failed"), errors[0][:200]
    if status != 0:
        return "traceback", f"exit {status}"
    worst, worst_name = 0.0, ""
    for name, (value, se, ok) in (record.get("estimates") or {}).items():
        ref = clean.get(name)
        if ref is None or se is None or not ok or not se > 0 or value is None:
            continue
        z = abs(value - ref[0]) / se
        if z > worst:
            worst, worst_name = z, name
    damage = [n for n in record.get("notes", []) if not n.split(": ", 1)[-1].startswith("using ")]
    off = worst > Z_LIMIT
    reason = f"worst {worst_name} {worst:.2f} s.e. from the clean fit"
    if damage:
        return ("recovered_off" if off else "recovered"), reason + f"; {len(damage)} note(s): {damage[0][:160]}"
    return ("silent_wrong" if off else "clean"), reason


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--files", type=int, default=None, help="damaged files (default 240)")
    parser.add_argument("--quick", action="store_true", help="24 files (a smoke run, ≤ 2 min; to bench_fuzz_quick.json)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--timeout", type=float, default=180.0, help="s per file before it counts as a hang")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--out", default=None, help="the JSON results (default benchmarks/results/bench_fuzz.json)")
    args = parser.parse_args()
    args.files = args.files or (24 if args.quick else 240)
    args.out = args.out or str(ROOT / "benchmarks" / "results" / f"bench_fuzz{'_quick' if args.quick else ''}.json")
    if args.worker:
        worker()
        return 0
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="omnijax-fuzz-") as tmp:
        folder = Path(tmp)
        corpus, bases = make_corpus(folder, args.files, args.seed)
        pool = Worker()
        references = {}
        for layout, base in bases.items():
            record = pool.run(base, folder / f"out_base_{layout}", args.timeout)
            if record.get("status") != 0:
                raise SystemExit(f"the clean {layout} file did not fit: {record}")
            references[layout] = record["estimates"]
        counts: dict = {}
        listed = []
        for k, item in enumerate(corpus):
            record = pool.run(Path(item["path"]), folder / f"out_{k}", args.timeout)
            outcome, reason = judge(record, references[item["layout"]])
            key = f"{item['mutation']}/{item['layout']}"
            counts.setdefault(key, {}).setdefault(outcome, 0)
            counts[key][outcome] += 1
            if outcome not in ("refused", "failed", "recovered", "clean"):
                listed.append({**item, "outcome": outcome, "reason": reason, "seconds": record.get("seconds")})
            print(f"[{k + 1}/{len(corpus)}] {key}: {outcome} ({record.get('seconds', 0) or 0:.1f} s) {reason[:120]}",
                  file=sys.stderr, flush=True)
            Path(item["path"]).unlink(missing_ok=True)
        pool.close()
    totals: dict = {}
    for per in counts.values():
        for outcome, n in per.items():
            totals[outcome] = totals.get(outcome, 0) + n
    import jax

    from omnijax.cpu import cpu_info

    result = {
        "benchmark": "bench_fuzz",
        "machine": {"platform": platform.platform(), "processor": platform.processor(), "python": platform.python_version(),
                    "cpu_count": os.cpu_count(), "jax": jax.__version__, "cpu_detected": cpu_info().as_dict()},
        "files": len(corpus), "seed": args.seed, "timeout_s": args.timeout, "z_limit": Z_LIMIT,
        "totals": totals, "by_mutation_and_layout": counts,
        "bugs": sum(totals.get(k, 0) for k in ("traceback", "hang", "died", "silent_wrong")),
        "not_passing": listed, "seconds": time.perf_counter() - t_start,
    }
    text = json.dumps(result, indent=2)
    print(text)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text + "\n")
    return 0 if result["bugs"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
