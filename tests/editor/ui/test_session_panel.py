"""Session panel: settings (same defaults as `cloudstudio host/join`), pose conversion, the
worker thread hosting and joining over a local mailbox (no window), and the whole editor under
Xvfb hosting a session that `cloudstudio join` follows.

Network rule: the mailbox listens on 127.0.0.1, ICE servers are none and only 127.0.0.1
candidates are offered, so nothing leaves this machine.
"""

from __future__ import annotations

import asyncio
import json
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from cloudstudio.editor import i18n
from cloudstudio.editor.jobs import QueueBridge
from cloudstudio.editor.session import codec
from cloudstudio.editor.session.transport import DEFAULT_ICE
from cloudstudio.editor.session.machines import ShowPose
from cloudstudio.editor.session.runtime import Invited
from cloudstudio.editor.session.signalling import PUBLIC_MAILBOX, LocalMailbox
from cloudstudio.editor.ui import session_worker as sp
from cloudstudio.io.errors import InputError
from scipy.spatial.transform import Rotation

pytest.importorskip("aiortc")
pytest.importorskip("wormhole_mailbox_server")

LOCAL = {"ice": ["none"], "loopback": True}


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


def test_defaults_are_those_of_the_cli(tmp_path: Path) -> None:
    s = sp.SessionSettings.load(tmp_path / "missing.json")
    assert s.mailbox_url == PUBLIC_MAILBOX and s.ice == DEFAULT_ICE and not s.loopback
    cfg = s.transport()
    assert [i.urls for i in cfg.ice_servers] == ["stun:stun.l.google.com:19302"]
    path = tmp_path / "settings.json"
    path.write_text(json.dumps({"session": {"mailbox": "ws://127.0.0.1:1/v1", **LOCAL}}))
    s = sp.SessionSettings.load(path)
    assert s.mailbox_url == "ws://127.0.0.1:1/v1"
    assert s.transport().ice_servers == () and s.transport().host_addresses == ("127.0.0.1",)


def test_damaged_settings_file_names_it(tmp_path: Path) -> None:
    path = tmp_path / "settings.json"
    path.write_text("{oops")
    with pytest.raises(InputError) as err:
        sp.SessionSettings.load(path)
    assert "settings.json" in err.value.what and "session" in err.value.fix


def test_pose_survives_the_wire() -> None:
    from cloudstudio.io.cameras import Intrinsics
    c2w = np.eye(4)
    c2w[:3, :3] = Rotation.from_euler("xyz", [20, -35, 170], degrees=True).as_matrix()
    c2w[:3, 3] = [1.25, -0.5, 3.0]
    msg = sp.pose_message(c2w, Intrinsics(640, 480, 500.0, 510.0, 320.0, 240.0))
    back = codec.decode(codec.encode(msg))
    # float32 on the wire: ~1e-7 relative, so 1e-6 absolute on these magnitudes
    np.testing.assert_allclose(sp.pose_c2w(back), c2w, atol=1e-6)
    assert (back.fx, back.fy, back.width, back.height) == (500.0, 510.0, 640, 480)


def test_every_session_notice_is_translated() -> None:
    import string

    from cloudstudio.editor.session.machines import NOTIFY_TEXT
    for lang in i18n.LANGUAGES:
        cat = i18n.load_catalogue(lang)
        for key, text in NOTIFY_TEXT.items():
            # the protocol's positional {0} {1} become named {a0} {a1} (the panel passes a0=...)
            positional = {int(n) for _, n, _, _ in string.Formatter().parse(text) if n}
            assert i18n.placeholders(cat[f"session.notify.{key}"]) == {f"a{i}" for i in positional}, key
    en = i18n.translator("en")
    assert en("session.notify.dropped", a0="ana", a1="10") == NOTIFY_TEXT["dropped"].format("ana", "10")


def _project(root: Path) -> Path:
    proj = root / "project"
    (proj / "sfm").mkdir(parents=True)
    (proj / "project.json").write_text(json.dumps({"schema": 1, "name": "room"}))
    (proj / "sfm" / "scene.json").write_text('{"schema": 1}')
    return proj


class Events(list):
    def of(self, kind) -> list:
        return [e for e in self if isinstance(e, kind)]


def _settings(tmp_path: Path, url: str, monkeypatch) -> None:
    (tmp_path / "config" / "cloudstudio").mkdir(parents=True)
    (tmp_path / "config" / "cloudstudio" / "settings.json").write_text(
        json.dumps({"session": {"mailbox": url, **LOCAL}}))
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "config"))


def test_worker_hosts_and_a_worker_follows(tmp_path: Path, mailbox, monkeypatch) -> None:
    _settings(tmp_path, mailbox.url, monkeypatch)
    bridge, tr = QueueBridge(), lambda: i18n.translator("en")
    got_h, got_v = Events(), Events()
    host, viewer = sp.SessionWorker(bridge, got_h.append, tr), sp.SessionWorker(bridge, got_v.append, tr)
    try:
        host.host(_project(tmp_path), sp.SessionSettings.load())
        bridge.run_until(lambda: got_h.of(Invited), 30)
        viewer.join(got_h.of(Invited)[0].code, tmp_path / "got", sp.SessionSettings.load())
        c2w = np.eye(4)
        c2w[:3, 3] = [0.5, 0.25, -1.0]
        from cloudstudio.io.cameras import Intrinsics
        pose = sp.pose_message(c2w, Intrinsics(64, 48, 50.0, 50.0, 32.0, 24.0))
        host.call(lambda s: s.local_pose(pose))
        bridge.run_until(lambda: got_v.of(ShowPose), 30)
        np.testing.assert_allclose(sp.pose_c2w(got_v.of(ShowPose)[-1].pose), c2w, atol=1e-6)
        bridge.run_until(lambda: any(e.viewers == 1 for e in got_h.of(sp.HostStatus)), 10)
        assert any((Path(e.folder) / "sfm" / "scene.json").is_file()
                   for e in got_v if type(e).__name__ == "SceneUnpacked")
        host.stop()
        bridge.run_until(lambda: got_h.of(sp.SessionEnded), 10)
        assert not got_h.of(sp.SessionError) and not got_v.of(sp.SessionError)
    finally:
        host.close()
        viewer.close()


def test_wrong_code_says_what_to_do(tmp_path: Path, mailbox, monkeypatch) -> None:
    _settings(tmp_path, mailbox.url, monkeypatch)
    bridge, tr = QueueBridge(), lambda: i18n.translator("en")
    got_h, got_v = Events(), Events()
    host, viewer = sp.SessionWorker(bridge, got_h.append, tr), sp.SessionWorker(bridge, got_v.append, tr)
    try:
        host.host(_project(tmp_path), sp.SessionSettings.load())
        bridge.run_until(lambda: got_h.of(Invited), 30)
        number = got_h.of(Invited)[0].code.split("-")[0]
        t0 = time.monotonic()
        viewer.join(f"{number}-wrong-words", tmp_path / "got", sp.SessionSettings.load())
        bridge.run_until(lambda: got_v.of(sp.SessionError), 15)
        err = got_v.of(sp.SessionError)[0]
        assert err.what == tr()("session.error.wrong_code"), err
        assert "type it again" in err.fix
        assert time.monotonic() - t0 < 10
    finally:
        host.close()
        viewer.close()


def test_unreachable_mailbox_says_what_to_do(tmp_path: Path) -> None:
    bridge, got = QueueBridge(), Events()
    worker = sp.SessionWorker(bridge, got.append, lambda: i18n.translator("en"))
    try:
        # port 9 (discard) on 127.0.0.1: nothing listens, the connection is refused at once
        worker.host(_project(tmp_path), sp.SessionSettings("ws://127.0.0.1:9/v1", ("none",), True))
        bridge.run_until(lambda: got.of(sp.SessionError), 30)
    finally:
        worker.close()
    err = got.of(sp.SessionError)[0]
    assert err.what.startswith("Could not reach the session") and "127.0.0.1:9" in err.what
    assert "settings.json" in err.fix and not got.of(Invited)


# ---------------------------------------------------------------------------- whole editor
def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "cloudstudio.cli", *args]


@pytest.mark.slow
def test_editor_hosts_and_cloudstudio_join_follows(editor_env, tiny_project: Path, tmp_path: Path,
                                                    mailbox) -> None:
    cfg = Path(editor_env["XDG_CONFIG_HOME"]) / "cloudstudio"
    cfg.mkdir(parents=True, exist_ok=True)
    (cfg / "settings.json").write_text(json.dumps({"session": {"mailbox": mailbox.url, **LOCAL}}))
    script = [{"do": "wait_proxy", "seconds": 0.5}, {"do": "share", "timeout": 60},
              {"do": "wait_viewers", "count": 1, "timeout": 90},
              {"do": "orbit", "degrees": 40, "seconds": 2.0}, {"do": "wait", "seconds": 1.5},
              {"do": "camera"}, {"do": "save_view"}, {"do": "wait", "seconds": 1.0},
              {"do": "stop_session", "timeout": 30}, {"do": "quit"}]
    env = {**editor_env, "PYTHONUNBUFFERED": "1"}
    editor = subprocess.Popen([sys.executable, "-m", "cloudstudio.editor.ui.cli_commands", "edit",
                               str(tiny_project), "--field-size", "32", "--script", json.dumps(script)],
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    log, join, lines = tmp_path / "follow.jsonl", None, []
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 180:
            line = editor.stdout.readline()
            if not line:
                break
            lines.append(line)
            m = re.match(r"EDITOR-SESSION-CODE (\S+)", line)
            if m and join is None:
                join = subprocess.Popen(_cli("join", m.group(1), "--out", str(tmp_path / "got"),
                                             "--follow-log", str(log), "--mailbox", mailbox.url,
                                             "--ice", "none", "--loopback"),
                                        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        editor.wait(60)
        assert join is not None, "".join(lines)[-3000:]
        out, _ = join.communicate(timeout=60)  # the host ended the session: the viewer exits
    finally:
        for proc in (editor, join):
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGKILL)
                proc.wait(10)
            if proc is not None:
                proc.stdout.close()
    text = "".join(lines)
    assert editor.returncode == 0, text[-3000:]
    assert join.returncode == 0, out[-3000:]
    steps = [json.loads(s[len("EDITOR-SCRIPT "):]) for s in text.splitlines() if s.startswith("EDITOR-SCRIPT ")]
    assert all(s["ok"] for s in steps) and "EDITOR-ERROR" not in text, steps
    print("host-in-editor:", {s["do"]: s["seconds"] for s in steps}, f"{len(log.read_text().splitlines())} poses")
    host_c2w = np.array(next(s for s in steps if s["do"] == "camera")["c2w"])
    poses = [json.loads(p) for p in log.read_text().splitlines()]
    positions = np.array([p["position"] for p in poses])
    # the follower saw the camera move (a 40 deg orbit) and ends on the host's resting camera
    assert len(poses) >= 2 and np.linalg.norm(positions.max(0) - positions.min(0)) > 1e-3
    last = np.eye(4)
    from cloudstudio.io.cameras import qvec_to_rotmat
    last[:3, :3] = qvec_to_rotmat(np.array(poses[-1]["quaternion"]))
    last[:3, 3] = poses[-1]["position"]
    np.testing.assert_allclose(last, host_c2w, atol=1e-5)
    # "Save this view" stored that same camera as the project's last saved view
    from cloudstudio.editor.ui.viewpoints import load_viewpoints
    np.testing.assert_allclose(load_viewpoints(tiny_project)[-1].matrix(), host_c2w, atol=1e-12)


@pytest.mark.slow
def test_editor_joins_and_follows_cloudstudio_host(editor_env, tmp_path: Path, mailbox) -> None:
    from cloudstudio.io.project import Project
    project = Project.create(tmp_path / "room")
    project.close_log()
    (project.root / "sfm" / "scene.json").write_text('{"schema": 1}')
    net = ["--mailbox", mailbox.url, "--ice", "none", "--loopback"]
    env = {**editor_env, "PYTHONUNBUFFERED": "1", "XDG_CACHE_HOME": str(tmp_path / "cache")}
    cfg = Path(editor_env["XDG_CONFIG_HOME"]) / "cloudstudio"
    cfg.mkdir(parents=True, exist_ok=True)
    (cfg / "settings.json").write_text(json.dumps({"session": {"mailbox": mailbox.url, **LOCAL}}))
    host = subprocess.Popen(_cli("host", str(project.root), "--orbit", *net), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=env)
    try:
        code = None
        t0 = time.monotonic()
        while code is None and time.monotonic() - t0 < 60:
            m = re.search(r"Session code: (\S+)", host.stdout.readline())
            code = m.group(1) if m else None
        assert code is not None, "the host printed no session code"
        # the 2 s wait lets the window finish starting, so the join's seconds measure the join
        script = [{"do": "wait", "seconds": 2.0}, {"do": "join", "code": code, "timeout": 90},
                  {"do": "wait", "seconds": 1.0},
                  {"do": "camera"}, {"do": "look_around", "free": True}, {"do": "wait", "seconds": 0.3},
                  {"do": "camera"}, {"do": "wait", "seconds": 1.0}, {"do": "camera"},
                  {"do": "look_around", "free": False}, {"do": "wait", "seconds": 1.0}, {"do": "camera"},
                  {"do": "orbit", "degrees": 30}, {"do": "wait", "seconds": 0.3}, {"do": "camera"},
                  {"do": "stop_session"}, {"do": "quit"}]
        proc = subprocess.run([sys.executable, "-m", "cloudstudio.editor.ui.cli_commands", "edit",
                               "--script", json.dumps(script)], env=env, capture_output=True, text=True,
                              timeout=240, cwd=tmp_path, check=False)
    finally:
        host.send_signal(signal.SIGTERM)
        try:
            host.wait(30)
        except subprocess.TimeoutExpired:
            host.kill()
            host.wait(10)
        host.stdout.close()
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    steps = [json.loads(s[len("EDITOR-SCRIPT "):]) for s in proc.stdout.splitlines()
             if s.startswith("EDITOR-SCRIPT ")]
    assert all(s["ok"] for s in steps), steps
    assert next(s for s in steps if s["do"] == "join")["poses"] > 0
    print("join-in-editor: code entered -> first pose shown",
          next(s for s in steps if s["do"] == "join")["seconds"], "s")
    cams = [s for s in steps if s["do"] == "camera"]
    following, free0, free1, back = (np.array(s["c2w"]) for s in cams[:4])
    # moving the camera by hand while following switched to looking around by itself
    assert [s["look_around"] for s in cams] == [False, True, True, False, True]

    def on_orbit(c2w: np.ndarray) -> bool:
        # `cloudstudio host --orbit` circles the origin at 2 m in the z = 0 plane, looking at it
        x, y, z = c2w[:3, 3]
        return abs(np.hypot(x, y) - 2.0) < 1e-3 and abs(z) < 1e-3 and \
            np.allclose(c2w[:3, 2], -c2w[:3, 3] / 2.0, atol=1e-3)
    assert on_orbit(following) and on_orbit(back)
    # looking around freely, the window's camera stays put while the host turns 36 deg/s;
    # snapping back follows again (1 s later: about 36 deg further round, far from free1)
    np.testing.assert_array_equal(free0, free1)
    assert np.linalg.norm(back[:3, 3] - free1[:3, 3]) > 0.3
