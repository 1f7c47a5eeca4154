"""The training process and its line protocol (nerf.train_process)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from cloudstudio.nerf.train_process import ProcessSettings, ProtocolError, TrainProcess, load_proxy, parse_event


def test_parse_event_accepts_the_protocol_and_rejects_anything_else() -> None:
    ev = parse_event(json.dumps({"event": "progress", "step": 3, "total": 10,
                                 "samples": [[3, 0.1, 20.5, None]]}))
    assert ev["step"] == 3 and ev["samples"] == [[3, 0.1, 20.5, None]]
    assert parse_event('{"event": "done", "record": {"reason": "max_steps"}}')["record"]["reason"] == "max_steps"
    for bad in ("Loading COLMAP...", "[1, 2]", '{"event": "reboot"}', '{"event": "snapshot", "step": 1}',
                '{"event": "progress", "step": 1, "total": 2, "samples": [[1, "x", 2, 3]]}',
                '{"event": "progress", "step": 1, "total": 2, "samples": [[1, 2]]}'):
        with pytest.raises(ProtocolError):
            parse_event(bad)


def test_send_rejects_unknown_commands(tmp_path: Path) -> None:
    proc = subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.read()"], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    tp = TrainProcess(proc, tmp_path / "log")
    with pytest.raises(ValueError):
        tp.send("rm -rf /")
    assert tp.send("cancel")
    proc.stdin.close()
    assert tp.wait(10) == 0
    assert tp.send("pause") is False  # gone: no exception


def test_process_settings_travel_as_json_and_bad_ones_are_refused() -> None:
    s = ProcessSettings(snapshot_every_s=0.5, metrics_every_s=0, proxy_every_s=-1.0, proxy_views=3, nice=0)
    assert ProcessSettings.from_json(s.to_json()) == s
    assert ProcessSettings.from_json("{}") == ProcessSettings()  # the defaults live in the dataclass only
    assert json.loads(ProcessSettings().to_json()) == {"snapshot_every_s": 10.0, "metrics_every_s": 0.2,
                                                        "proxy_every_s": 30.0, "proxy_views": 12, "nice": 10}
    for bad in ('{"snapshot_every": 1}', "[]", '{"proxy_views": 2.5}', '{"nice": true}', '{"metrics_every_s": "1"}',
                '{"proxy_views": 0}'):
        with pytest.raises(ValueError):
            ProcessSettings.from_json(bad)


def _config_json(steps: int) -> str:
    from cloudstudio.nerf.trainer import TrainConfig
    cfg = TrainConfig.for_preset("cpu-fast")
    cfg.device, cfg.max_steps, cfg.early_stop = "cpu", steps, False
    return cfg.to_json()


def test_a_missing_project_comes_back_as_a_user_error_event(tmp_path: Path) -> None:
    tp = TrainProcess.start(tmp_path / "nowhere", _config_json(5), tmp_path / "log.txt")
    events = list(tp.events())
    assert tp.wait(60) == 1
    assert [e["event"] for e in events] == ["error"] and events[0]["user"] is True
    assert "nowhere" in events[0]["what"] and events[0]["fix"]


@pytest.mark.slow
def test_the_process_trains_snapshots_and_saves_when_its_parent_goes(tmp_path: Path) -> None:
    from cloudstudio.io.synthetic import write_scene
    from cloudstudio.nerf import checkpoint as ckpt
    from cloudstudio.nerf.render_api import TrainedModel
    scene = tmp_path / "room"
    write_scene(scene, "room-living-3", n_views=6, width=48, height=36)
    tp = TrainProcess.start(scene, _config_json(10_000), tmp_path / "log.txt",
                            ProcessSettings(snapshot_every_s=0.0, metrics_every_s=0.0, proxy_every_s=1e9, proxy_views=3))
    seen, steps = [], []
    for ev in tp.events():
        seen.append(ev["event"])
        if ev["event"] == "progress":
            steps += [s[0] for s in ev["samples"]]
            if steps[-1] >= 3 and not tp.proc.stdin.closed:
                tp.proc.stdin.close()  # the editor went away: the process must stop and save
        if ev["event"] == "snapshot":
            assert TrainedModel.load_file(ev["path"], "cpu").step == ev["step"]
        if ev["event"] == "proxy":
            points, colors, step = load_proxy(ev["path"])
            assert points.shape == colors.shape and len(points) == ev["points"] and step == ev["step"]
    assert tp.wait(60) == 0
    assert seen[0] == "started" and seen[-1] == "done" and "snapshot" in seen
    # proxies: the first snapshot's and the final one (1e9 s apart otherwise)
    assert seen.count("proxy") == 2 and seen[-2] == "proxy"
    assert steps == list(range(1, len(steps) + 1)) and len(steps) < 10_000
    assert ckpt.load_checkpoint(scene / "model")["step"] == steps[-1]
    assert json.loads((scene / "model" / ckpt.SUMMARY_NAME).read_text())["step"] == steps[-1]
