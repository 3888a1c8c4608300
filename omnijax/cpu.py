"""What this machine's CPU offers, detected at run time, and the XLA:CPU options chosen from it.

Compiler options that depend on the CPU (the preferred vector width) must follow the CPU the
process runs on, never an assumption about it: :func:`cpu_info` reads the OS's description
(Linux ``/proc/cpuinfo`` and ``/sys/devices/system/cpu/cpu0/cache``, macOS ``sysctl``) and
:func:`xla_cpu_options` turns it into the options of this project's CPU kernels. Benchmarks
record :meth:`CpuInfo.as_dict` with their results.

Detection is best effort: whatever the OS does not say (or says in a form not understood here)
is None, and nothing in this module raises on an unreadable or unexpected description. Only the
standard library is used, and nothing global (JAX's configuration included) changes on import.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import platform
import subprocess
import sys
from pathlib import Path
from typing import Callable

__all__ = ["CpuInfo", "cpu_info", "xla_cpu_options", "linux_cpu_info", "darwin_cpu_info"]

# The SIMD extensions that decide how XLA:CPU should vectorise, in the order they are reported.
# x86: the 256-bit (avx, avx2, fma) and 512-bit (avx512*) families; aarch64: Advanced SIMD
# (Linux calls it "asimd", macOS "neon": the same 128-bit ISA) and the scalable vectors (sve*).
SIMD_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512dq", "avx512bw", "avx512vl",
              "neon", "asimd", "sve", "sve2")

# macOS reports each extension as its own sysctl key (1 when present, 0 or no key when not).
_DARWIN_FLAG_KEYS = {
    "sse4_2": "hw.optional.sse4_2", "avx": "hw.optional.avx1_0", "avx2": "hw.optional.avx2_0",
    "fma": "hw.optional.fma", "avx512f": "hw.optional.avx512f", "avx512dq": "hw.optional.avx512dq",
    "avx512bw": "hw.optional.avx512bw", "avx512vl": "hw.optional.avx512vl", "neon": "hw.optional.neon",
}
_SYSCTL_TIMEOUT_S = 2.0  # a sysctl read is milliseconds; the timeout only guards against a hang


@dataclasses.dataclass(frozen=True)
class CpuInfo:
    """The CPU this process runs on, as the OS describes it (None: the OS did not say).

    Attributes:
        model: the marketing name ("AMD EPYC 7B13", "Apple M2"), or a vendor/part code where
            the OS gives no name (Linux on ARM).
        architecture: ``platform.machine()`` ("x86_64", "aarch64", "arm64", …).
        logical_cores: logical CPUs of the machine (hardware threads), not only those this
            process may use.
        flags: the :data:`SIMD_FLAGS` present on every logical CPU, in that order (an empty
            tuple: the flags were read and none of them is there).
        vector_width_bits: the widest SIMD vectors the CPU runs, in bits: 512 with avx512f, 256
            with avx or avx2, 128 otherwise (SSE, NEON; SVE's length is not read and counts as 128).
        l1d_bytes, l2_bytes, l3_bytes: size of one instance of the level-1 data, level-2 and
            level-3 caches seen by CPU 0, in bytes (per core for L1d and usually L2; L3 is
            usually shared, see ``*_shared_by``).
        l1d_shared_by, l2_shared_by, l3_shared_by: how many logical CPUs share that instance
            (Linux only: ``shared_cpu_list``).
    """

    model: str | None = None
    architecture: str | None = None
    logical_cores: int | None = None
    flags: tuple[str, ...] | None = None
    vector_width_bits: int | None = None
    l1d_bytes: int | None = None
    l2_bytes: int | None = None
    l3_bytes: int | None = None
    l1d_shared_by: int | None = None
    l2_shared_by: int | None = None
    l3_shared_by: int | None = None

    def has(self, flag: str) -> bool:
        """Whether ``flag`` (one of :data:`SIMD_FLAGS`) was detected; False when flags are unknown."""
        if flag not in SIMD_FLAGS:
            raise ValueError(f"flag: expected one of {SIMD_FLAGS}, got {flag!r}")
        return self.flags is not None and flag in self.flags

    def as_dict(self) -> dict:
        """The fields as a JSON-ready dict (flags as a list)."""
        fields = dataclasses.asdict(self)
        if self.flags is not None:
            fields["flags"] = list(self.flags)
        return fields


def _widest_vector_bits(flags: tuple[str, ...] | None) -> int | None:
    """The widest SIMD vector width [bits] that ``flags`` promise (None when flags are unknown)."""
    if flags is None:
        return None
    if "avx512f" in flags:
        return 512
    if "avx2" in flags or "avx" in flags:  # AVX already has 256-bit float vectors; AVX2 adds integers
        return 256
    return 128


def xla_cpu_options(info: CpuInfo | None = None) -> dict[str, object]:
    """XLA:CPU compiler options for this project's CPU kernels, chosen from ``info`` (default: :func:`cpu_info`).

    Returns a new dict each call:
        ``xla_cpu_use_fusion_emitters``: always False: the classic emitters vectorise the sweep's
            variadic time reduction, the newer fusion emitters compile it to scalar code.
        ``xla_cpu_prefer_vector_width``: 512 [bits], only where avx512f was detected; otherwise
            absent, so XLA keeps its own default (256) instead of being asked for a width the CPU
            lacks.
    """
    info = cpu_info() if info is None else info
    if not isinstance(info, CpuInfo):
        raise TypeError(f"info: expected a CpuInfo or None, got {type(info).__name__}")
    options: dict[str, object] = {"xla_cpu_use_fusion_emitters": False}
    if info.has("avx512f"):
        options["xla_cpu_prefer_vector_width"] = 512
    return options


@functools.cache
def cpu_info() -> CpuInfo:
    """This machine's :class:`CpuInfo`, read once per process (never raises)."""
    try:
        if sys.platform.startswith("linux"):
            info = linux_cpu_info()
        elif sys.platform == "darwin":
            info = darwin_cpu_info()
        else:
            info = CpuInfo(model=platform.processor() or None, architecture=platform.machine() or None)
    except Exception:  # noqa: BLE001 - detection is advisory: a surprise must not stop an import
        info = CpuInfo(architecture=platform.machine() or None)
    if info.logical_cores is None:
        info = dataclasses.replace(info, logical_cores=os.cpu_count())
    return info


# ----------------------------------------------------------------------------- Linux


def linux_cpu_info(root: Path | str = "/", architecture: str | None = None) -> CpuInfo:
    """:class:`CpuInfo` from ``<root>/proc/cpuinfo`` and ``<root>/sys/devices/system/cpu/cpu0/cache``.

    Args:
        root: the file-system root to read under (a test's folder of sample files).
        architecture: ``platform.machine()`` of that machine (default: this one's).
    """
    root = Path(root)
    text = _read_text(root / "proc" / "cpuinfo")
    processors = _parse_cpuinfo(text) if text is not None else []
    flags = _common_simd_flags(processors)
    caches = _read_sysfs_caches(root / "sys" / "devices" / "system" / "cpu" / "cpu0" / "cache")
    return CpuInfo(
        model=_linux_model(processors),
        architecture=architecture if architecture is not None else (platform.machine() or None),
        logical_cores=len(processors) or None,
        flags=flags,
        vector_width_bits=_widest_vector_bits(flags),
        **caches,
    )


def _parse_cpuinfo(text: str) -> list[dict[str, str]]:
    """The ``key: value`` blocks of /proc/cpuinfo that describe one logical CPU each."""
    blocks, current = [], {}
    for line in text.splitlines() + [""]:
        key, colon, value = line.partition(":")
        if colon:
            current[key.strip().lower()] = value.strip()
        elif not line.strip() and current:
            blocks.append(current)
            current = {}
    # aarch64 kernels may put machine-wide lines (Hardware, Serial) in a block of their own.
    return [block for block in blocks if "processor" in block]


def _common_simd_flags(processors: list[dict[str, str]]) -> tuple[str, ...] | None:
    """The SIMD flags every logical CPU lists (a thread may migrate to any of them)."""
    listed = [block.get("flags", block.get("features")) for block in processors]
    if not listed or any(flags is None for flags in listed):
        return None
    common = set.intersection(*(set(flags.split()) for flags in listed))
    if "asimd" in common:
        common.add("neon")  # AArch64's Advanced SIMD is NEON; report it under both names
    return tuple(flag for flag in SIMD_FLAGS if flag in common)


def _linux_model(processors: list[dict[str, str]]) -> str | None:
    if not processors:
        return None
    first = processors[0]
    if first.get("model name"):
        return first["model name"]
    if "cpu implementer" in first:  # Linux on ARM names no model, only JEDEC vendor and part codes
        return f"implementer {first['cpu implementer']} part {first.get('cpu part', '?')}"
    return first.get("cpu model") or first.get("cpu") or None


_CACHE_FIELDS = {(1, "data"): "l1d", (2, "unified"): "l2", (3, "unified"): "l3"}


def _read_sysfs_caches(cache_dir: Path) -> dict[str, int | None]:
    """``l1d_bytes`` … ``l3_shared_by`` from the ``index*/{level,type,size,shared_cpu_list}`` files."""
    fields: dict[str, int | None] = {f"{name}_{what}": None for name in _CACHE_FIELDS.values()
                                     for what in ("bytes", "shared_by")}
    try:
        indices = sorted(cache_dir.glob("index*"))
    except OSError:
        return fields
    for index in indices:
        level, kind = _read_text(index / "level"), _read_text(index / "type")
        if level is None or kind is None or not level.strip().isdigit():
            continue
        name = _CACHE_FIELDS.get((int(level), kind.strip().lower()))
        if name is None:
            continue  # instruction caches, level-4 caches
        size_text = _read_text(index / "size")
        shared_text = _read_text(index / "shared_cpu_list")
        fields[f"{name}_bytes"] = _size_bytes(size_text) if size_text is not None else None
        fields[f"{name}_shared_by"] = _cpu_list_count(shared_text) if shared_text is not None else None
    return fields


_SIZE_UNITS = {"": 1, "K": 2**10, "M": 2**20, "G": 2**30}


def _size_bytes(text: str) -> int | None:
    """``"32K"``, ``"1M"``, ``"512"`` (sysfs' binary multiples) in bytes; None if not of that form."""
    text = text.strip().upper().removesuffix("B")
    digits, unit = (text[:-1], text[-1]) if text[-1:].isalpha() else (text, "")
    if not digits.isdigit() or unit not in _SIZE_UNITS:
        return None
    return int(digits) * _SIZE_UNITS[unit]


def _cpu_list_count(text: str) -> int | None:
    """How many CPUs a list like ``"0-3,8-11"`` names; None if not of that form."""
    count = 0
    for part in text.strip().split(","):
        first, dash, last = part.partition("-")
        if not first.isdigit() or (dash and not last.isdigit()):
            return None
        count += int(last) - int(first) + 1 if dash else 1
    return count or None


def _read_text(path: Path) -> str | None:
    try:
        return path.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return None


# ----------------------------------------------------------------------------- macOS


def darwin_cpu_info(sysctl: Callable[[str], str | None] | None = None) -> CpuInfo:
    """:class:`CpuInfo` from macOS ``sysctl`` keys.

    Args:
        sysctl: key -> its value as text, or None where the key does not exist (default: run
            ``sysctl -n KEY`` with a timeout; a test passes a dict's ``get``).
    """
    sysctl = _run_sysctl if sysctl is None else sysctl

    def integer(key: str) -> int | None:
        value = sysctl(key)
        value = value.strip() if value is not None else ""
        return int(value) if value.isdigit() else None

    answers = {flag: integer(key) for flag, key in _DARWIN_FLAG_KEYS.items()}
    # A key that does not exist means "not this kind of CPU" (no avx512f key on Apple silicon);
    # only when none answers at all are the flags unknown.
    known = any(value is not None for value in answers.values())
    flags = tuple(flag for flag in SIMD_FLAGS if answers.get(flag)) if known else None
    model = sysctl("machdep.cpu.brand_string")
    # hw.l*cachesize of 0 means "no such cache" (Apple silicon has no L3).
    caches = {f"{name}_bytes": integer(f"hw.{key}cachesize") or None
              for name, key in (("l1d", "l1d"), ("l2", "l2"), ("l3", "l3"))}
    return CpuInfo(
        model=(model or "").strip() or None,
        architecture=platform.machine() or None,
        logical_cores=integer("hw.logicalcpu"),
        flags=flags,
        vector_width_bits=_widest_vector_bits(flags),
        **caches,
    )


def _run_sysctl(key: str) -> str | None:
    try:
        done = subprocess.run(["sysctl", "-n", key], capture_output=True, text=True, timeout=_SYSCTL_TIMEOUT_S)
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout if done.returncode == 0 else None
