"""CPU detection (omnijax.cpu) from fixed samples of /proc, /sys and sysctl, and on this machine."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from omnijax import cpu
from omnijax.cpu import CpuInfo, darwin_cpu_info, linux_cpu_info, xla_cpu_options

# Abridged /proc/cpuinfo blocks (real field names and flag spellings; most flags left out).
XEON_AVX512 = """\
processor	: {n}
vendor_id	: GenuineIntel
cpu family	: 6
model		: 85
model name	: Intel(R) Xeon(R) Platinum 8259CL CPU @ 2.50GHz
cache size	: 36608 KB
flags		: fpu vme de pse tsc msr sse sse2 ssse3 fma cx16 sse4_1 sse4_2 avx f16c avx2 bmi2 avx512f avx512dq avx512cd avx512bw avx512vl avx512_vnni
power management:

"""
EPYC_AVX2 = """\
processor	: {n}
vendor_id	: AuthenticAMD
cpu family	: 25
model name	: AMD EPYC 7B13 64-Core Processor
cache size	: 512 KB
flags		: fpu de pse tsc msr pae sse sse2 pni ssse3 fma cx16 sse4_1 sse4_2 avx f16c avx2 bmi1 bmi2 sha_ni vaes
power management:

"""
NEOVERSE = """\
processor	: {n}
BogoMIPS	: 243.75
Features	: fp asimd evtstrm aes pmull sha1 sha2 crc32 atomics fphp asimdhp cpuid asimdrdm lrcpc dcpop asimddp ssbs
CPU implementer	: 0x41
CPU architecture: 8
CPU variant	: 0x3
CPU part	: 0xd0c
CPU revision	: 1

"""

# (level, type, size, shared_cpu_list) of cpu0's index0… as sysfs lists them.
XEON_CACHES = [(1, "Data", "32K", "0,48"), (1, "Instruction", "32K", "0,48"), (2, "Unified", "1024K", "0,48"),
               (3, "Unified", "36608K", "0-23,48-71")]
EPYC_CACHES = [(1, "Data", "32K", "0-1"), (1, "Instruction", "32K", "0-1"), (2, "Unified", "512K", "0-1"),
               (3, "Unified", "32768K", "0-15")]
NEOVERSE_CACHES = [(1, "Data", "64K", "0"), (1, "Instruction", "64K", "0"), (2, "Unified", "1024K", "0"),
                   (3, "Unified", "32768K", "0-63")]


def write_machine(root: Path, block: str, cores: int, caches) -> Path:
    """A file-system root holding proc/cpuinfo (``cores`` blocks) and cpu0's sysfs cache folders."""
    (root / "proc").mkdir(parents=True)
    (root / "proc" / "cpuinfo").write_text("".join(block.format(n=n) for n in range(cores)))
    cache_dir = root / "sys" / "devices" / "system" / "cpu" / "cpu0" / "cache"
    for index, (level, kind, size, shared) in enumerate(caches):
        folder = cache_dir / f"index{index}"
        folder.mkdir(parents=True)
        for name, value in (("level", level), ("type", kind), ("size", size), ("shared_cpu_list", shared)):
            (folder / name).write_text(f"{value}\n")
    return root


def test_avx512_xeon(tmp_path):
    info = linux_cpu_info(write_machine(tmp_path, XEON_AVX512, 4, XEON_CACHES), architecture="x86_64")
    assert info.model == "Intel(R) Xeon(R) Platinum 8259CL CPU @ 2.50GHz"
    assert info.logical_cores == 4
    assert info.flags == ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512dq", "avx512bw", "avx512vl")
    assert info.vector_width_bits == 512
    assert (info.l1d_bytes, info.l2_bytes, info.l3_bytes) == (32 * 2**10, 2**20, 36608 * 2**10)
    assert (info.l1d_shared_by, info.l2_shared_by, info.l3_shared_by) == (2, 2, 48)
    assert xla_cpu_options(info) == {"xla_cpu_use_fusion_emitters": False, "xla_cpu_prefer_vector_width": 512}


def test_avx2_epyc(tmp_path):
    info = linux_cpu_info(write_machine(tmp_path, EPYC_AVX2, 2, EPYC_CACHES), architecture="x86_64")
    assert info.model == "AMD EPYC 7B13 64-Core Processor"
    assert info.flags == ("sse4_2", "avx", "avx2", "fma")
    assert not info.has("avx512f")
    assert info.vector_width_bits == 256
    assert (info.l1d_bytes, info.l2_bytes, info.l3_bytes) == (32 * 2**10, 512 * 2**10, 32 * 2**20)
    assert info.l3_shared_by == 16
    # No width asked for: XLA keeps its default instead of a width this CPU lacks.
    assert xla_cpu_options(info) == {"xla_cpu_use_fusion_emitters": False}


def test_aarch64(tmp_path):
    info = linux_cpu_info(write_machine(tmp_path, NEOVERSE, 2, NEOVERSE_CACHES), architecture="aarch64")
    assert info.model == "implementer 0x41 part 0xd0c"  # ARM's Linux names no model
    assert info.architecture == "aarch64"
    assert info.flags == ("neon", "asimd")
    assert info.vector_width_bits == 128
    assert (info.l1d_bytes, info.l2_bytes, info.l3_bytes) == (64 * 2**10, 2**20, 32 * 2**20)
    assert xla_cpu_options(info) == {"xla_cpu_use_fusion_emitters": False}


def test_flags_are_those_of_every_cpu(tmp_path):
    # A thread may run on any CPU: a flag one of them lacks is not offered.
    mixed = XEON_AVX512.format(n=0) + EPYC_AVX2.format(n=1)
    (tmp_path / "proc").mkdir()
    (tmp_path / "proc" / "cpuinfo").write_text(mixed)
    info = linux_cpu_info(tmp_path, architecture="x86_64")
    assert info.vector_width_bits == 256 and not info.has("avx512f")


def test_unreadable_machine_is_none(tmp_path):
    info = linux_cpu_info(tmp_path, architecture="x86_64")  # no proc/, no sys/
    assert info == CpuInfo(architecture="x86_64")
    assert xla_cpu_options(info) == {"xla_cpu_use_fusion_emitters": False}


def test_malformed_sysfs_is_none(tmp_path):
    write_machine(tmp_path, EPYC_AVX2, 1, [(1, "Data", "lots", "0-x"), ("two", "Unified", "512K", "0"),
                                          (3, "Unified", "8M", "0-7")])
    info = linux_cpu_info(tmp_path, architecture="x86_64")
    assert (info.l1d_bytes, info.l1d_shared_by, info.l2_bytes) == (None, None, None)
    assert (info.l3_bytes, info.l3_shared_by) == (8 * 2**20, 8)


def test_apple_silicon_sysctl():
    keys = {"machdep.cpu.brand_string": "Apple M2\n", "hw.optional.neon": "1\n", "hw.logicalcpu": "8\n",
            "hw.l1dcachesize": "65536\n", "hw.l2cachesize": "4194304\n", "hw.l3cachesize": "0\n"}
    info = darwin_cpu_info(keys.get)
    assert (info.model, info.logical_cores, info.flags, info.vector_width_bits) == ("Apple M2", 8, ("neon",), 128)
    assert (info.l1d_bytes, info.l2_bytes, info.l3_bytes) == (65536, 4 * 2**20, None)
    assert xla_cpu_options(info) == {"xla_cpu_use_fusion_emitters": False}


def test_intel_mac_sysctl():
    keys = {"machdep.cpu.brand_string": "Intel(R) Xeon(R) W-3245 CPU @ 3.20GHz", "hw.optional.avx1_0": "1",
            "hw.optional.avx2_0": "1", "hw.optional.fma": "1", "hw.optional.avx512f": "1",
            "hw.optional.avx512bw": "1", "hw.optional.avx512vl": "0", "hw.l3cachesize": "23068672"}
    info = darwin_cpu_info(keys.get)
    assert info.flags == ("avx", "avx2", "fma", "avx512f", "avx512bw")
    assert info.vector_width_bits == 512 and info.l3_bytes == 23068672
    assert xla_cpu_options(info)["xla_cpu_prefer_vector_width"] == 512
    assert darwin_cpu_info({}.get) == CpuInfo(architecture=info.architecture)  # sysctl says nothing


def test_arguments_are_checked():
    with pytest.raises(ValueError, match="flag"):
        CpuInfo(flags=("avx2",)).has("avx-512")
    with pytest.raises(TypeError, match="CpuInfo"):
        xla_cpu_options({"flags": ("avx512f",)})


def test_this_machine():
    info = cpu.cpu_info()
    assert info is cpu.cpu_info()  # read once
    json.dumps(info.as_dict())
    assert info.logical_cores is None or info.logical_cores >= 1
    assert info.vector_width_bits in (None, 128, 256, 512)
    options = xla_cpu_options()
    assert options is not xla_cpu_options()  # a caller may change its copy
    assert ("xla_cpu_prefer_vector_width" in options) == info.has("avx512f")
    from omnijax.sweep import core

    assert core.CPU_COMPILER_OPTIONS == options
