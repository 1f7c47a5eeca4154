"""`cloudstudio host` and `cloudstudio join` as a user runs them: two processes, a code, poses.

A local mailbox runs in this process on 127.0.0.1; both commands get --mailbox pointing at it,
--ice none and --loopback, so nothing leaves this machine.
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from cloudstudio.editor.session.signalling import LocalMailbox
from cloudstudio.io.project import Project


@pytest.fixture
def mailbox():
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    box = asyncio.run_coroutine_threadsafe(LocalMailbox().start(), loop).result(30)
    yield box
    asyncio.run_coroutine_threadsafe(box.stop(), loop).result(30)
    loop.call_soon_threadsafe(loop.stop)
    thread.join(10)
    loop.close()


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "cloudstudio.cli", *args]


def _read_code(proc: subprocess.Popen, timeout_s: float = 30.0) -> str:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        line = proc.stdout.readline()
        m = re.search(r"Session code: (\S+)", line)
        if m:
            return m.group(1)
    raise AssertionError("the host printed no session code")


def test_host_and_join_mirror_the_camera(tmp_path: Path, mailbox) -> None:
    project = Project.create(tmp_path / "room")
    project.close_log()
    (project.root / "sfm" / "scene.json").write_text('{"schema": 1}')
    (project.root / "frames" / "00000.jpg").write_bytes(b"not shared")  # not on the whitelist
    net = ["--mailbox", mailbox.url, "--ice", "none", "--loopback"]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    host = subprocess.Popen(_cli("host", str(project.root), "--orbit", *net), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=env)
    try:
        code = _read_code(host)
        log = tmp_path / "follow.jsonl"
        join = subprocess.Popen(_cli("join", code, "--out", str(tmp_path / "got"), "--follow-log", str(log),
                                     *net), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                env=env)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 60 and (not log.exists() or len(log.read_text().splitlines()) < 60):
            time.sleep(0.2)
        host.send_signal(signal.SIGTERM)  # the host ends the session: the viewer must exit cleanly
        out, _ = join.communicate(timeout=60)
        assert join.returncode == 0, out
    finally:
        if host.poll() is None:
            host.kill()
        host.wait(30)
        host.stdout.close()
    poses = [json.loads(line) for line in log.read_text().splitlines()]
    assert len(poses) >= 60  # about one second of the host's 60 Hz orbit
    seqs = [p["seq"] for p in poses]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)  # only newer poses are shown
    # the orbit is a 2 m circle around the origin in the z = 0 plane
    for p in poses:
        x, y, z = p["position"]
        assert abs((x * x + y * y) ** 0.5 - 2.0) < 1e-3 and abs(z) < 1e-6
    got = [str(q.relative_to(tmp_path / "got")) for q in (tmp_path / "got").rglob("*") if q.is_file()
           and ".cache" not in q.parts]
    assert any(g.endswith("project.json") for g in got) and any(g.endswith("scene.json") for g in got)
    assert not any(g.endswith("00000.jpg") for g in got)  # frames are not part of the shared scene


def test_join_with_a_malformed_code_says_what_to_type(tmp_path: Path) -> None:
    proc = subprocess.run(_cli("join", "not a code", "--out", str(tmp_path / "o"), "--ice", "none",
                               "--mailbox", "ws://127.0.0.1:9/v1"),
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "What to do" in proc.stderr and "7-guitar-sunset" in proc.stderr
