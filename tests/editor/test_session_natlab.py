"""The session through real NATs: a lab of network namespaces this file builds and deletes.

Network rule: every address used is inside the lab's own namespaces (10.77.x.y, natlab.py
docstring); the lab has no link to the real network. The host runs behind a cone NAT (nat-h);
viewers behind a second cone NAT (nat-c) or a symmetric one (nat-s); coturn and the mailbox sit
on the "wan" bridge. Each test asserts that aioice was given only the lab's STUN/TURN server.

Figures (pose latency host send -> viewer ShowPose, across processes with CLOCK_MONOTONIC) are
printed with -s; no link delay is added in the lab, so they are the stack's own costs plus the
NAT/relay hops on this machine. The bounds asserted are loose (2 shared cores); the targets
(p99 <= 10 ms cone, <= 50 ms relay) are the bench's: `cloudstudio bench session --nat cone`.

Needs root, iproute2, iptables and coturn; skips with the reason otherwise.
"""

from __future__ import annotations

import subprocess
import time

import numpy as np
import pytest

pytest.importorskip("aiortc")
pytest.importorskip("wormhole_mailbox_server")

from cloudstudio.bench import natlab

WHY_NOT = natlab.unavailable()
pytestmark = pytest.mark.skipif(WHY_NOT is not None, reason=WHY_NOT or "")
STREAM_S = 1.5  # pose streaming measured per test: ~90 poses at 60 Hz


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    built = natlab.build_lab(tmp_path_factory.mktemp("natlab"))
    names = list(built.namespaces)
    assert len(names) == 7  # wan + 3 routers + 3 LANs
    try:
        yield built
    finally:
        built.close()
    left = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True,
                          check=True).stdout
    assert not [n for n in names if n in left]  # close() deleted every namespace it made


@pytest.fixture
def roles(lab):
    """Role processes started by a test; stopped at its end even when it fails."""
    started: list[natlab.Role] = []
    yield started
    for r in started:
        if r.proc.poll() is None:
            r.proc.terminate()
            r.proc.wait(5)


def lab_servers() -> list[list]:
    return [[natlab.WAN_ADDR, natlab.TURN_PORT], [natlab.WAN_ADDR, natlab.TURN_PORT]]


def stream_one_viewer(lab, roles, side: str) -> tuple[dict, dict, dict]:
    """Host on nat-h, one viewer on `side`; returns (first_pose event, host report, viewer's)."""
    host = natlab.host_role(lab)
    roles.append(host)
    code = host.expect("code", 30)["code"]
    viewer = natlab.viewer_role(lab, side, code, f"viewer-{side}")
    roles.append(viewer)
    first = viewer.expect("first_pose", 30)
    time.sleep(STREAM_S)
    host.send("stop")  # the host ends the session: the viewer is told and reports by itself
    host_report = host.expect("report", 15)
    viewer_report = viewer.expect("report", 15)
    assert host.wait() == 0 and viewer.wait() == 0
    return first, host_report, viewer_report


def check_latency(host_report: dict, viewer_report: dict, label: str, p99_max: float) -> None:
    lat = natlab.latencies_ms(host_report, viewer_report)
    # 60 Hz for >= STREAM_S s after the first pose = 90 poses; on 2 shared cores 70 were seen
    # once (the host's loop starved), so ask for half: a sample for the percentiles, no more
    assert len(lat) >= 0.5 * 60 * STREAM_S
    p50, p99 = np.percentile(lat, [50, 99])
    print(f"\n{label}: pose latency p50 {p50:.2f} ms, p99 {p99:.2f} ms over {len(lat)} poses "
          "(no link delay added)")
    assert 0 < p50 <= p99 < p99_max


def test_cone_nats_connect_directly_by_hole_punching(lab, roles) -> None:
    _, hrep, vrep = stream_one_viewer(lab, roles, "c")
    local, remote, ltype, rtype = vrep["final"]["pair"]
    # the viewer reached the host at its router's public address (srflx, port kept by
    # MASQUERADE), from its own LAN address: through both NATs, not through the relay
    assert (ltype, rtype) == ("host", "srflx") or (ltype, rtype) == ("host", "prflx")
    assert local[0] == lab.lan_addr("c") and remote[0] == lab.public_addr("h")
    assert "relay" in vrep["final"]["gathered"]  # the relay was on offer and not chosen
    assert vrep["final"]["ice_servers"] == lab_servers()
    (hlink,) = hrep["links"].values()
    assert hlink["pair"][1][0] == lab.public_addr("c") and "relay" not in hlink["pair"][2:]
    assert hlink["ice_servers"] == lab_servers()
    assert vrep["first_pose_s"] < 5.0  # code entered -> first mirrored pose (~1.5 s seen)
    assert vrep["state"] == "closed" and vrep["attempts"] == 1
    check_latency(hrep, vrep, "cone/cone direct", 100.0)


def test_symmetric_nat_falls_back_to_the_turn_relay(lab, roles) -> None:
    _, hrep, vrep = stream_one_viewer(lab, roles, "s")
    pair = vrep["final"]["pair"]
    # nat-s gives each destination its own port: no punched pair works, one end is coturn's
    assert "relay" in pair[2:]
    relay_end = pair[0] if pair[2] == "relay" else pair[1]
    assert relay_end[0] == natlab.WAN_ADDR
    assert vrep["final"]["ice_servers"] == lab_servers()
    (hlink,) = hrep["links"].values()
    assert "relay" in hlink["pair"][2:]
    assert vrep["state"] == "closed"
    check_latency(hrep, vrep, "symmetric via TURN", 200.0)


def test_wrong_code_is_rejected_with_no_data_exchanged(lab, roles) -> None:
    host = natlab.host_role(lab)
    roles.append(host)
    code = host.expect("code", 30)["code"]
    wrong = code.split("-")[0] + "-wrong-words"  # the right nameplate, other words
    viewer = natlab.viewer_role(lab, "c", wrong, "intruder")
    roles.append(viewer)
    vrep = viewer.expect("report", 30)
    assert viewer.wait() == 2
    assert vrep["error"].startswith("WrongCodeError")
    assert vrep["seconds"] <= 1.0  # SPAKE2 mismatch after one mailbox round trip (~0.3 s)
    # the viewer never made a peer connection, so no SDP, no candidate, no pose went anywhere
    assert vrep["attempts"] == 0 and vrep["links"] == 0 and vrep["shown"] == []
    assert host.expect("burned", 10)["code"] == code
    fresh = host.expect("code", 10)["code"]  # the host offers a new code at once
    assert fresh != code
    host.send("stop")
    hrep = host.expect("report", 15)
    assert hrep["offers_received"] == 0 and hrep["links"] == {} and hrep["burned"] == [code]


def test_lab_routers_drop_unsolicited_wan_input(lab) -> None:
    """The property that makes the NATs real (DESIGN §8): only replies come in from the WAN."""
    for side in natlab.SIDES:
        rules = lab.sh(f"nat-{side}", "iptables-save")
        assert "-A FORWARD -i wan -j DROP" in rules and "-A INPUT -i wan -j DROP" in rules
        masq = [ln for ln in rules.splitlines() if "MASQUERADE" in ln]
        assert masq == ["-A POSTROUTING -o wan -j MASQUERADE"
                        + (" --random" if natlab.SIDES[side][0] == "symmetric" else "")]
    # a LAN host cannot reach another home's LAN (private addresses are not routed)
    out = lab.sh("lan-h", "ip", "route", "get", lab.lan_addr("c"))
    assert "via 10.77.11.1" in out  # only via its router, which has no route onward
    with pytest.raises(RuntimeError, match="unreachable"):
        lab.sh("nat-h", "ip", "route", "get", lab.lan_addr("c"))
