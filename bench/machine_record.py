"""The machine a benchmark ran on, for every bench JSON (nerf/machine.py ``describe``).

``with_machine(record, load_before)`` adds ``record["machine"]``: CPU model, the instruction-set
flags that matter (avx2, avx512f, avx512_bf16, amx), torch's version and CPU capability, ISA
limits from the environment, cores, torch threads, and the load average before (``START_LOAD``,
noted when the bench package is imported, unless the bench passes its own) and after. Figures from two machines are not comparable; ratios within one JSON are.
"""

from __future__ import annotations

import os

try:
    START_LOAD: list[float] | None = [round(x, 2) for x in os.getloadavg()]  # when the bench began
except (OSError, AttributeError):
    START_LOAD = None


def with_machine(record: dict, load_before: list[float] | None = None) -> dict:
    """``record`` with "machine" set (a dict record) -> the same object; ``load_before``
    defaults to the load when the bench package was first imported (the run's start)."""
    from cloudstudio.nerf.machine import describe, load_average

    info = describe()
    info["load_before"] = load_before if load_before is not None else START_LOAD
    info["load_after"] = load_average()
    record["machine"] = info
    return record
