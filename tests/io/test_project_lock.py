"""io.project.project_lock: one training per project; the second is refused and told who holds it."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest
from cloudstudio.io.project import ProjectBusy, project_lock

HOLD = """
import sys, time
from cloudstudio.io.project import project_lock
with project_lock(sys.argv[1], "train"):
    print("held", flush=True)
    time.sleep(60)
"""


def test_a_second_process_is_refused_with_the_holders_name_and_a_kill_frees_it(tmp_path: Path) -> None:
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(ProjectBusy, match=f"train by process {holder.pid}"):
            with project_lock(tmp_path, "train"):
                pass
    finally:
        holder.kill()  # kill -9: the OS drops the flock
        holder.wait()
        holder.stdout.close()
    deadline = time.monotonic() + 5
    while True:
        try:
            with project_lock(tmp_path, "train"):
                break
        except ProjectBusy:
            assert time.monotonic() < deadline
            time.sleep(0.05)


def test_the_lock_is_reentrant_within_a_process(tmp_path: Path) -> None:
    with project_lock(tmp_path, "train"):
        with project_lock(tmp_path, "train (demo)"):
            pass
        out = subprocess.run([sys.executable, "-c", HOLD, str(tmp_path)], capture_output=True, text=True, timeout=60)
        assert out.returncode != 0 and "is busy" in out.stderr  # still held after the inner block
    with project_lock(tmp_path, "train"):  # and released after the outer one
        pass
