"""Device choice: bfloat16 on a CPU that has no bfloat16 instructions is named as slow."""

from __future__ import annotations

from pathlib import Path

from protocol.devices import cpu_flags, cpu_info, slow_bfloat16

AVX2_ONLY = {"sse4_2", "avx", "avx2", "fma"}


def test_bfloat16_on_a_cpu_without_its_instructions_is_called_slow_and_says_what_to_set():
    reason = slow_bfloat16("cpu", "bfloat16", AVX2_ONLY)
    assert reason is not None and "learner.precision = 'float32'" in reason


def test_no_warning_where_bfloat16_is_fast_or_not_asked_for_or_the_cpu_is_unknown():
    assert slow_bfloat16("cpu", "bfloat16", AVX2_ONLY | {"avx512_bf16"}) is None
    assert slow_bfloat16("cpu", "bfloat16", AVX2_ONLY | {"amx_bf16"}) is None
    assert slow_bfloat16("cuda", "bfloat16", AVX2_ONLY) is None
    assert slow_bfloat16("cpu", "float32", AVX2_ONLY) is None
    assert slow_bfloat16("cpu", "bfloat16", set()) is None  # no /proc/cpuinfo: say nothing


def test_cpu_flags_come_from_cpuinfo_and_are_empty_without_it(tmp_path: Path):
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nmodel name\t: Some CPU\nflags\t\t: fpu sse4_2 avx2 fma\n\n"
                       "processor\t: 1\nflags\t\t: fpu sse4_2 avx2 fma\n")
    assert cpu_flags(cpuinfo) == {"fpu", "sse4_2", "avx2", "fma"}
    assert cpu_info(cpuinfo) == ("Some CPU", {"fpu", "sse4_2", "avx2", "fma"})
    assert cpu_flags(tmp_path / "missing") == set()
