"""`cloudstudio bench session`: join time, pose latency, scene throughput, rejoin, control loss.

Everything runs in ONE process and ONE asyncio loop on loopback: a local mailbox server on
127.0.0.1, a host and N viewers, ICE with no servers and 127.0.0.1 host candidates only (no link
delay is added: these are the protocol's and the stack's own costs, on this machine's shared
cores; the host's figures include the viewers' work, since they share the process).

Figures (JSON keys, kept exactly): viewers; join_seconds = the slowest viewer's time from the
code entered (ViewerSession.join) to its first mirrored pose, viewers joining one after another
as invitations are used; pose_latency_ms_p50 / _p99 = host send (perf_counter, before the
Broadcast) to ShowPose at each viewer, over all viewers, while the host streams at 60 Hz for
`--seconds`; scene_mb_per_s = the first viewer's scene package (random, incompressible,
`--scene-mb` MB in a real package) from its first SceneProgress to SceneReady, in 10^6 bytes / s (the other
viewers hold it in their cache, as on a rejoin); rejoin_seconds = one viewer's link cut (both
directions, no close sent) to its next mirrored pose; lost_control_messages = epochs of a
control churn (host hands control to each viewer and back, during streaming) that some viewer
never saw as LeaderChanged. Extra keys: pose_latency_ms_max and poses_over_100ms (the soak's
"no pose older than 100 ms when shown"), poses_shown_per_sent, stream_seconds and the process's
CPU (host + viewers: they share the process).

--nat cone|symmetric runs the same figures through the network-namespace NAT lab
(bench/natlab.py; needs root, iproute2, iptables, coturn): the host behind a cone NAT,
every viewer behind a second cone NAT or a symmetric one, coturn (STUN+TURN) and the mailbox on
the lab's wan bridge, each side in its own process (`ip netns exec`); latency is host send to
viewer ShowPose on the kernel's one CLOCK_MONOTONIC, over the poses shown during the `--seconds`
window. No link delay is added. Viewers 2.. use the first viewer's scene cache (as the loopback
run does), so scene_mb_per_s is the first viewer's and the others' joins are ICE + handshake.
The transport applies ice_policy.prefer_direct_pairs (relay checks wait up to 1 s for direct ones, and
a peer's check restarts ours); the ICE pair each viewer used is printed, not written.
"""

from __future__ import annotations

import asyncio
import json
import os
import sys
import tempfile
import time
from pathlib import Path

KEYS = ("viewers", "join_seconds", "pose_latency_ms_p50", "pose_latency_ms_p99",
        "scene_mb_per_s", "rejoin_seconds", "lost_control_messages")


def _percentile(values: list[float], q: float) -> float:
    import numpy as np
    return float(np.percentile(np.asarray(values, float), q)) if values else float("nan")


def _pose(x: float):
    from cloudstudio.editor.session import codec
    return codec.Pose(0, 0, 0, (x, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), 500.0, 500.0, 320.0, 240.0,
                      640, 480)


async def _wait(cond, timeout_s: float, what: str) -> None:
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout_s:
            raise RuntimeError(f"bench: timed out waiting for {what}")
        await asyncio.sleep(0.005)


async def run_bench(n_viewers: int, seconds: float, scene_mb: float, work: Path) -> dict:
    from cloudstudio.editor.session.machines import (BytesScene, LeaderChanged, SceneProgress,
                                                     SceneReady, ShowPose)
    from cloudstudio.editor.session.runtime import HostSession, SceneCache, ViewerSession
    from cloudstudio.editor.session.signalling import LocalMailbox
    from cloudstudio.editor.session.transport import TransportConfig

    transport = TransportConfig(ice_servers=(), host_addresses=("127.0.0.1",))
    from cloudstudio.editor.session.package import pack_scene
    proj = work / "project"
    (proj / "model").mkdir(parents=True)
    (proj / "project.json").write_text('{"schema": 1}')
    (proj / "model" / "checkpoint.pt").write_bytes(os.urandom(int(scene_mb * 1e6)))
    scene = BytesScene(pack_scene(proj), "bench")
    mailbox = await LocalMailbox().start()
    sent_at: dict[int, float] = {}
    latencies: list[float] = []
    leader_seen: list[set[int]] = [set() for _ in range(n_viewers)]
    shown = [0] * n_viewers
    scene_t: dict[str, float] = {}

    def viewer_log(i: int):
        def on(e):
            now = time.perf_counter()
            if isinstance(e, ShowPose):
                shown[i] += 1
                if e.pose.epoch == 1 and e.pose.seq in sent_at:
                    latencies.append((now - sent_at[e.pose.seq]) * 1e3)
            elif isinstance(e, LeaderChanged):
                leader_seen[i].add(e.epoch)
            elif i == 0 and isinstance(e, SceneProgress):
                scene_t.setdefault("start", now)
            elif i == 0 and isinstance(e, SceneReady):
                scene_t["end"] = now
        return on

    host = HostSession(scene, mailbox_url=mailbox.url, transport=transport)
    host.start()
    stop = asyncio.Event()

    async def stream() -> None:
        x, period = 0.0, 1 / 60
        next_t = time.perf_counter()
        while not stop.is_set():
            x += 0.001
            if host.machine.leader == host.machine.name:
                t = time.perf_counter()
                host.local_pose(_pose(x))
                sent_at[host.machine._seq] = t
            next_t += period
            await asyncio.sleep(max(0.0, next_t - time.perf_counter()))

    streamer = asyncio.ensure_future(stream())
    viewers, joins = [], []
    shared_cache = SceneCache(work / "cache-shared")
    for i in range(n_viewers):
        code = await host.invite()
        cache = SceneCache(work / "cache-first") if i == 0 else shared_cache
        v = ViewerSession(code, name=f"viewer{i + 1}", mailbox_url=mailbox.url,
                          transport=transport, cache=cache, out_dir=work / f"out{i}",
                          on_effect=viewer_log(i))
        viewers.append(v)
        t0 = time.perf_counter()
        await v.join()
        await _wait(lambda i=i: shown[i] > 0, 60.0, f"viewer{i + 1}'s first pose")
        joins.append(time.perf_counter() - t0)
        if i == 0:
            shared_cache.put(scene.sha256, scene.data)
    latencies.clear()
    shown_before, sent_before = sum(shown), len(sent_at)
    cpu0, wall0 = time.process_time(), time.perf_counter()
    await asyncio.sleep(seconds)
    cpu = (time.process_time() - cpu0) / (time.perf_counter() - wall0)
    delivered = (sum(shown) - shown_before) / max(1, (len(sent_at) - sent_before) * n_viewers)
    lat = list(latencies)

    churn: set[int] = set()
    for v in viewers:
        host.grant_to(v.machine.name)
        churn.add(host.machine.epoch)
        await asyncio.sleep(0.05)
        host.take_control()
        churn.add(host.machine.epoch)
        await asyncio.sleep(0.05)
    await asyncio.sleep(1.0)
    lost = sum(len(churn - seen) for seen in leader_seen)

    victim = n_viewers - 1
    before = shown[victim]
    viewers[victim].current_link().sever()
    t_cut = time.perf_counter()
    # a pose already in flight may still land: wait for the machine to notice first
    await _wait(lambda: viewers[victim].machine.state.value != "following", 20.0, "the drop")
    before = shown[victim]
    await _wait(lambda: shown[victim] > before, 30.0, "the rejoined viewer's next pose")
    rejoin = time.perf_counter() - t_cut

    stop.set()
    await streamer
    await host.stop()
    for v in viewers:
        await v.leave()
    await mailbox.stop()
    mb_s = scene.size_bytes / 1e6 / (scene_t["end"] - scene_t["start"]) if "end" in scene_t \
        else 0.0
    print(f"host process CPU {100 * cpu:.0f}% of one core (host + {n_viewers} viewers), "
          f"poses shown/sent {delivered:.4f}, joins {[round(j, 3) for j in joins]}",
          file=sys.stderr)
    return {"viewers": n_viewers, "join_seconds": round(max(joins), 4),
            "pose_latency_ms_p50": round(_percentile(lat, 50), 3),
            "pose_latency_ms_p99": round(_percentile(lat, 99), 3),
            "scene_mb_per_s": round(mb_s, 3), "rejoin_seconds": round(rejoin, 3),
            "lost_control_messages": lost,
            # extras: the soak's "no pose older than 100 ms when shown" and the host's load
            "pose_latency_ms_max": round(max(lat), 3) if lat else None,
            "poses_over_100ms": int(sum(1 for ms in lat if ms > 100.0)),
            "poses_shown_per_sent": round(delivered, 5), "stream_seconds": seconds,
            "process_cpu_percent_of_one_core": round(100 * cpu, 1)}


def run_nat_bench(nat: str, n_viewers: int, seconds: float, scene_mb: float, work: Path) -> dict:
    """The figures through the NAT lab (module docstring); blocking, drives role processes."""
    from cloudstudio.bench import natlab
    side = {"cone": "c", "symmetric": "s"}[nat]
    lab = natlab.build_lab(work / "lab")
    try:
        host = natlab.host_role(lab, scene_mb=scene_mb)
        viewers, firsts = [], []
        for i in range(n_viewers):  # one after another, as invitations are used
            code = host.expect("code", 60)["code"]
            cache = natlab.viewer_cache(lab, "viewer1") if i else None  # as on a rejoin
            viewers.append(natlab.viewer_role(lab, side, code, f"viewer{i + 1}", cache))
            firsts.append(viewers[-1].expect("first_pose", 60))
        t_a = time.monotonic()
        time.sleep(seconds)
        t_b = time.monotonic()
        host.send("churn")
        churned = host.expect("churned", 30)["epochs"]
        time.sleep(1.0)
        viewers[-1].send("sever")
        rejoin = viewers[-1].expect("rejoined", 60)
        host.send("stop")
        hrep = host.expect("report", 30)
        reps = [v.expect("report", 30) for v in viewers]
    finally:
        lab.close()
    lat = [ms for rep in reps for ms in natlab.latencies_ms(
        hrep, {"shown": [s for s in rep["shown"] if t_a <= s[2] <= t_b]})]
    sc = reps[0]["scene"]
    mb_s = hrep["scene_bytes"] / 1e6 / (sc["end"] - sc["start"]) if "end" in sc else 0.0
    pairs = [f"{f['pair'][2]}->{f['pair'][3]}" for f in firsts]
    print(f"NAT lab ({nat}, no link delay): ICE pairs at first pose {pairs}, after the rejoin "
          f"{rejoin['pair'][2]}->{rejoin['pair'][3]}; poses matched {len(lat)}; joins "
          f"{[round(f['first_pose_s'], 3) for f in firsts]}",
          file=sys.stderr)
    return {"viewers": n_viewers, "join_seconds": round(max(f["first_pose_s"] for f in firsts), 4),
            "pose_latency_ms_p50": round(_percentile(lat, 50), 3),
            "pose_latency_ms_p99": round(_percentile(lat, 99), 3),
            "scene_mb_per_s": round(mb_s, 3), "rejoin_seconds": round(rejoin["seconds"], 3),
            "lost_control_messages": sum(len(set(churned) - set(r["leaders"])) for r in reps)}


def main(args) -> int:
    nat = getattr(args, "nat", None)
    if nat:
        from cloudstudio.bench.natlab import unavailable
        why = unavailable()
        if why:
            from cloudstudio.io.errors import InputError
            raise InputError(f"--nat {nat}: {why}.",
                             "Run as root with iproute2, iptables and coturn installed, or "
                             "without --nat for the loopback figures.")
    with tempfile.TemporaryDirectory(prefix="cloudstudio-bench-session-") as tmp:
        if nat:
            rec = run_nat_bench(nat, args.viewers, args.seconds, args.scene_mb, Path(tmp))
        else:
            rec = asyncio.run(run_bench(args.viewers, args.seconds, args.scene_mb, Path(tmp)))
    for k in KEYS:
        print(f"{k:24s} {rec[k]}")
    name = f"session-{args.viewers}" + (f"-{nat}" if nat else "") + ".json"
    path = Path(args.json) if args.json else Path(__file__).resolve().parent / "results" / name
    path.parent.mkdir(parents=True, exist_ok=True)
    from cloudstudio.bench.machine_record import with_machine
    path.write_text(json.dumps(with_machine(rec), indent=2) + "\n")
    print(f"wrote {path}", file=sys.stderr)
    return 0
