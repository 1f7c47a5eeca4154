"""The machine a benchmark ran on, for every bench JSON (nerf/machine.py ``describe``).

``with_machine(record, load_before)`` adds ``record["machine"]``: CPU model, the instruction-set
flags that matter (avx2, avx512f, avx512_bf16, amx), torch's version and CPU capability, ISA
limits from the environment, cores, torch threads, and the load average before (when the bench
noted it) and after. Figures from two machines are not comparable; ratios within one JSON are.
"""

from __future__ import annotations


def with_machine(record: dict, load_before: list[float] | None = None) -> dict:
    """``record`` with "machine" set (a dict record) -> the same object."""
    from cloudstudio.nerf.machine import describe, load_average

    info = describe()
    info["load_before"] = load_before
    info["load_after"] = load_average()
    record["machine"] = info
    return record
