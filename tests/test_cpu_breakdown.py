"""The actor's CPU split: each part gets the CPU spent inside it, the rest is not lost."""

from __future__ import annotations

import threading

import pytest

from actors.cpu_breakdown import PARTS, CpuBreakdown


def busy(n: int) -> int:
    return sum(i * i for i in range(n))


def test_parts_get_their_own_cpu_and_other_threads_are_counted_apart():
    cpu = CpuBreakdown()
    with cpu.part("env"):
        busy(300_000)
    busy(100_000)  # the loop's own work: main_rest
    worker = threading.Thread(target=busy, args=(300_000,))
    worker.start()
    worker.join()
    figures = cpu.figures()
    assert set(figures) == {f"cpu/{p}_s" for p in PARTS} | {"cpu/main_rest_s", "cpu/other_threads_s"}
    assert figures["cpu/env_s"] > 0 and figures["cpu/main_rest_s"] > 0 and figures["cpu/other_threads_s"] > 0
    assert figures["cpu/policy_s"] == 0.0
    # three times the work inside the part as outside it, counted in CPU time (load does not change it)
    assert figures["cpu/env_s"] > figures["cpu/main_rest_s"]


def test_a_part_that_is_not_one_of_the_steps_parts_is_named_with_those_that_are():
    cpu = CpuBreakdown()
    with pytest.raises(KeyError) as error:
        cpu.part("physics")
    assert "'physics'" in str(error.value) and all(part in str(error.value) for part in PARTS)
    with cpu.part("env"):  # an exception inside a part still counts its CPU, and goes on up
        try:
            with cpu.part("masks"):
                busy(50_000)
                raise ValueError("inside")
        except ValueError:
            pass
    assert cpu.seconds["masks"] > 0 and cpu.seconds["env"] >= cpu.seconds["masks"]
