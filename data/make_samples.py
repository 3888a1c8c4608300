"""Regenerate the sample logs in this folder from their specs, deterministically.

    python data/make_samples.py            # all samples
    python data/make_samples.py omni4      # some of them

For each NAME in SAMPLES it runs ``omnijax simulate --spec data/NAME.toml --out
data/NAME.mcap`` (the same code path users get), which writes ``data/NAME.mcap`` and
``data/NAME.truth.json``. The logs depend only on the specs (their seeds included) and the
omnijax version: running it twice gives byte-identical files. It checks that every file
stays under 2 MB and that reading it back gives the signals its truth recorded.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
SAMPLES = ("omni3", "omni3_short", "omni3_json", "omni4", "mecanum4")
MAX_BYTES = 2_000_000
# read-back means vs the truth digest: float64 round-off of the writer/reader's arithmetic
# (quaternion -> yaw), far below any noise level in the logs
DIGEST_RTOL = 1e-9


def _close(a, b) -> bool:
    if isinstance(a, dict):
        return all(_close(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b))
    if isinstance(a, float):
        return abs(a - b) <= DIGEST_RTOL * max(1.0, abs(a))
    return a == b


def make(name: str) -> None:
    """Write data/NAME.mcap and data/NAME.truth.json from data/NAME.toml, then check them."""
    from omnijax.cli import main

    out = HERE / f"{name}.mcap"
    status = main(["simulate", "--spec", str(HERE / f"{name}.toml"), "--out", str(out)])
    if status != 0:
        raise SystemExit(f"make_samples: omnijax simulate failed for {name} (exit {status})")
    size = out.stat().st_size
    if size >= MAX_BYTES:
        raise SystemExit(f"make_samples: {out.name} is {size} bytes, over the {MAX_BYTES} limit")
    truth = json.loads((HERE / f"{name}.truth.json").read_text())
    try:
        from omnijax.logs import read_log
    except ImportError:  # the reader is not there yet: nothing to check against
        print(f"{name}: {size / 1e6:.2f} MB (not read back: omnijax.logs.read_log missing)", file=sys.stderr)
        return
    from omnijax.synthetic import signal_digest

    digest = signal_digest(read_log(out))
    if not _close(truth["signals"], digest):
        raise SystemExit(f"make_samples: {out.name} read back differs from its truth's signal digest")
    print(f"{name}: {size / 1e6:.2f} MB, read back matches its truth", file=sys.stderr)


def main(argv: list[str]) -> int:
    names = argv or list(SAMPLES)
    for name in names:
        if name not in SAMPLES:
            raise SystemExit(f"make_samples: unknown sample {name!r} (expected one of {', '.join(SAMPLES)})")
        make(name)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
