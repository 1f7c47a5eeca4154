"""A NAT lab in Linux network namespaces: a STUN/TURN server, home routers, hosts behind them.

Topology (every namespace is created here, named ``<prefix>-<role>``, and deleted by
``NatLab.close``; private 10.77.x.y addresses exist only inside these namespaces, nothing is
connected to the real network, so no packet can leave them):

    wan   bridge "br0" 10.77.0.1/24: coturn (STUN+TURN, UDP 3478, relay ports 49152-49999) and
          the magic-wormhole mailbox (TCP 4000); a default route on br0 (coturn needs one, §8)
    nat-h / nat-c / nat-s   routers, "wan" 10.77.0.{11,12,13}/24, "lan" 10.77.{11,12,13}.1/24
    lan-h / lan-c / lan-s   one host each at 10.77.{11,12,13}.2/24, default route via its router

``nat-h`` (the sharing host's) and ``nat-c`` are cone NATs: plain MASQUERADE, which on Linux
keeps the source port and so maps endpoint-independently (filtering is port-restricted: only
replies to a conntrack entry come in). ``nat-s`` is symmetric: MASQUERADE --random gives every
new destination its own external port, so the port the STUN server saw is useless to the peer
and hole punching fails. Every router drops unsolicited WAN input, FORWARD and INPUT, as a real
one does (without that, a lab "NAT" forwards anything and every pair connects, §8). The routers
have no default route: a LAN address of one home is unreachable from another, as on the
internet. IPv6 is disabled in every namespace so no link-local path exists. No link delay is
added (figures measure the stack plus NAT/relay hops on this machine's cores).

Processes inside the namespaces (``ip netns exec NS python -m cloudstudio.bench.natlab
ROLE``): ``mailbox`` (in wan), ``host`` and ``viewer`` (in a lan namespace) run the real
HostSession / ViewerSession (the role functions below) and talk to the driver with one JSON line per
event on stdout and commands on stdin. Latency is measured across processes with
time.monotonic (CLOCK_MONOTONIC is one clock for the whole kernel; network namespaces do not
change it).

Needs root, iproute2 (``ip``, ``ss``), iptables, coturn (``turnserver``), util-linux
(``setpriv``) and procps (``sysctl``); ``unavailable()`` says which is missing. Thread
affinity: the driver (NatLab, Role) is synchronous, one thread plus a reader thread per role.
"""

from __future__ import annotations

import json
import os
import queue
import secrets
import shutil
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

WAN_ADDR = "10.77.0.1"
TURN_PORT = 3478
MAILBOX_PORT = 4000
SIDES = {"h": ("cone", 11), "c": ("cone", 12), "s": ("symmetric", 13)}  # key: (nat, subnet)


def unavailable() -> str | None:
    """Why the lab cannot be built here (None when it can): not root, a tool missing, or the
    kernel/sandbox refuses network namespaces (tried with a throw-away one)."""
    if os.geteuid() != 0:
        return "the NAT lab needs root (network namespaces, iptables)"
    for tool, pkg in (("ip", "iproute2"), ("iptables", "iptables"), ("turnserver", "coturn"),
                      ("setpriv", "util-linux"), ("sysctl", "procps")):
        if shutil.which(tool) is None:
            return f"the NAT lab needs `{tool}` (apt-get install {pkg})"
    probe = f"csnlprobe{secrets.token_hex(3)}"
    res = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True,
                         check=False)
    if res.returncode != 0:
        return f"cannot create a network namespace here: {res.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True, check=False)
    return None


def _run(*argv: str) -> str:
    res = subprocess.run(argv, capture_output=True, text=True, timeout=20, check=False)
    if res.returncode != 0:
        raise RuntimeError(f"natlab: `{' '.join(argv)}` failed: {res.stderr.strip()}")
    return res.stdout


@dataclass
class NatLab:
    """A built lab; ``close()`` stops its processes and deletes its namespaces."""

    prefix: str
    work: Path
    turn_user: str = "natlab"
    turn_password: str = field(default_factory=lambda: secrets.token_hex(12))
    namespaces: list[str] = field(default_factory=list)
    procs: list[subprocess.Popen] = field(default_factory=list)
    readers: list[threading.Thread] = field(default_factory=list)

    def ns(self, role: str) -> str:
        return f"{self.prefix}-{role}"

    @property
    def mailbox_url(self) -> str:
        return f"ws://{WAN_ADDR}:{MAILBOX_PORT}/v1"

    def ice_specs(self) -> list[str]:
        """--ice values for the roles: the lab's own STUN and TURN, nothing else."""
        return [f"stun:{WAN_ADDR}:{TURN_PORT}",
                f"turn:{WAN_ADDR}:{TURN_PORT}?user={self.turn_user}&password={self.turn_password}"]

    @staticmethod
    def lan_addr(side: str) -> str:
        return f"10.77.{SIDES[side][1]}.2"

    @staticmethod
    def public_addr(side: str) -> str:
        return f"10.77.0.{SIDES[side][1]}"

    def exec_argv(self, role: str, *argv: str) -> list[str]:
        return ["ip", "netns", "exec", self.ns(role), *argv]

    def sh(self, role: str, *argv: str) -> str:
        return _run(*self.exec_argv(role, *argv))

    def close(self) -> None:
        for p in self.procs:  # a process inside a namespace keeps it alive: stop ours first
            if p.poll() is None:
                p.terminate()
        for p in self.procs:
            try:
                p.wait(3)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(3)
        for t in self.readers:  # they end at the EOF of a process that exited
            t.join(3)
        for p in self.procs:
            for pipe in (p.stdin, p.stdout):
                if pipe is not None:
                    pipe.close()
        errors = []
        for name in reversed(self.namespaces):
            res = subprocess.run(["ip", "netns", "del", name], capture_output=True, text=True,
                                 check=False)
            if res.returncode != 0:
                errors.append(f"{name}: {res.stderr.strip()}")
        self.namespaces.clear()
        if errors:
            raise RuntimeError("natlab: could not delete " + "; ".join(errors))


def build_lab(work: Path | str, prefix: str | None = None) -> NatLab:
    """Create the namespaces, links, NAT rules, coturn and the mailbox. Closes itself on error."""
    lab = NatLab(prefix or f"csnl{secrets.token_hex(3)}", Path(work))
    lab.work.mkdir(parents=True, exist_ok=True)
    try:
        _make_namespace(lab, "wan")
        lab.sh("wan", "ip", "link", "add", "br0", "type", "bridge")
        lab.sh("wan", "ip", "addr", "add", f"{WAN_ADDR}/24", "dev", "br0")
        lab.sh("wan", "ip", "link", "set", "br0", "up")
        lab.sh("wan", "ip", "route", "add", "default", "dev", "br0")
        for side, (nat, net) in SIDES.items():
            _make_home(lab, side, nat, net)
        _start_coturn(lab)
        _start_mailbox(lab)
    except BaseException:
        lab.close()
        raise
    return lab


def _make_namespace(lab: NatLab, role: str) -> None:
    _run("ip", "netns", "add", lab.ns(role))
    lab.namespaces.append(lab.ns(role))
    lab.sh(role, "ip", "link", "set", "lo", "up")
    lab.sh(role, "sysctl", "-qw", "net.ipv6.conf.all.disable_ipv6=1",
           "net.ipv6.conf.default.disable_ipv6=1")


def _veth(lab: NatLab, a: tuple[str, str], b: tuple[str, str]) -> None:
    """A veth pair created directly in two namespaces (names need not be unique on the host)."""
    _run("ip", "link", "add", a[1], "netns", lab.ns(a[0]), "type", "veth",
         "peer", "name", b[1], "netns", lab.ns(b[0]))


def _make_home(lab: NatLab, side: str, nat: str, net: int) -> None:
    router, lan = f"nat-{side}", f"lan-{side}"
    _make_namespace(lab, router)
    _make_namespace(lab, lan)
    _veth(lab, ("wan", f"p{side}"), (router, "wan"))
    lab.sh("wan", "ip", "link", "set", f"p{side}", "master", "br0", "up")
    _veth(lab, (router, "lan"), (lan, "eth0"))
    for cmd in (("ip", "addr", "add", f"10.77.0.{net}/24", "dev", "wan"),
                ("ip", "addr", "add", f"10.77.{net}.1/24", "dev", "lan"),
                ("ip", "link", "set", "wan", "up"), ("ip", "link", "set", "lan", "up"),
                ("sysctl", "-qw", "net.ipv4.ip_forward=1")):
        lab.sh(router, *cmd)
    masq = ["iptables", "-t", "nat", "-A", "POSTROUTING", "-o", "wan", "-j", "MASQUERADE"]
    lab.sh(router, *masq, *(["--random"] if nat == "symmetric" else []))
    for chain in ("FORWARD", "INPUT"):  # a real router: only replies come in from the WAN
        lab.sh(router, "iptables", "-A", chain, "-i", "wan", "-m", "state", "--state",
               "ESTABLISHED,RELATED", "-j", "ACCEPT")
        lab.sh(router, "iptables", "-A", chain, "-i", "wan", "-j", "DROP")
    lab.sh(lan, "ip", "addr", "add", f"10.77.{net}.2/24", "dev", "eth0")
    lab.sh(lan, "ip", "link", "set", "eth0", "up")
    lab.sh(lan, "ip", "route", "add", "default", "via", f"10.77.{net}.1")


def _spawn(lab: NatLab, role: str, argv: list[str], log_name: str,
           events: bool = True) -> subprocess.Popen:
    """Start argv in namespace `role`; stderr (and stdout unless `events`) to a log file.

    `setpriv --pdeathsig TERM` (util-linux; kept across `ip netns exec`, which execs in place)
    ends the process when the driver dies, so a killed test leaves no coturn or role process
    holding a namespace; it replaces a preexec_fn, which is unsafe with the reader threads.
    """
    pipe = subprocess.PIPE
    with open(lab.work / log_name, "w", encoding="utf-8") as log:  # the child has its own copy
        p = subprocess.Popen(lab.exec_argv(role, "setpriv", "--pdeathsig", "TERM", "--", *argv),
                             stdin=pipe if events else None, stdout=pipe if events else log,
                             stderr=log, text=True, bufsize=1)
    lab.procs.append(p)
    return p


def _start_coturn(lab: NatLab) -> None:
    """coturn on the wan address only: long-term credentials of this run, no TLS, no CLI."""
    d = lab.work / "turn"
    d.mkdir(exist_ok=True)
    argv = ["turnserver", "-n", f"--listening-ip={WAN_ADDR}", f"--relay-ip={WAN_ADDR}",
            f"--listening-port={TURN_PORT}", "--min-port=49152", "--max-port=49999",
            "--lt-cred-mech", f"--user={lab.turn_user}:{lab.turn_password}",
            "--realm=natlab.test", "--fingerprint", "--no-tls", "--no-dtls", "--no-cli",
            "--no-tcp-relay", f"--userdb={d / 'turndb'}", f"--pidfile={d / 'turn.pid'}",
            "--log-file=stdout", "--simple-log"]
    p = _spawn(lab, "wan", argv, "turnserver.log", events=False)
    deadline = time.monotonic() + 10
    while f"{WAN_ADDR}:{TURN_PORT}" not in lab.sh("wan", "ss", "-Hlun"):
        if p.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"natlab: turnserver did not start (see {lab.work}/turnserver.log)")
        time.sleep(0.05)


def _start_mailbox(lab: NatLab) -> None:
    role = Role(lab, "wan", ["mailbox", "--listen", WAN_ADDR, "--port", str(MAILBOX_PORT)],
                "mailbox")
    role.expect("ready", 20)


class Role:
    """A natlab role process in a namespace; events are JSON lines `{"event": ..., ...}`."""

    def __init__(self, lab: NatLab, ns_role: str, args: list[str], name: str) -> None:
        self.name = name
        self.log_path = lab.work / f"{name}.log"
        argv = [sys.executable, "-m", "cloudstudio.bench.natlab", *args]
        self.proc = _spawn(lab, ns_role, argv, f"{name}.log")
        self.events: queue.Queue = queue.Queue()
        reader = threading.Thread(target=self._read, daemon=True, name=f"natlab-{name}")
        reader.start()
        lab.readers.append(reader)

    def _read(self) -> None:
        for line in self.proc.stdout:
            if line.startswith("{"):
                self.events.put(json.loads(line))
        self.events.put(None)

    def expect(self, event: str, timeout_s: float) -> dict:
        """The next event named `event` (earlier other events are dropped)."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                item = self.events.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                item = "timeout"
            if item is None or item == "timeout":
                tail = self.log_path.read_text(errors="replace")[-2000:]
                why = "exited" if item is None else f"timed out after {timeout_s} s"
                raise RuntimeError(f"natlab {self.name}: {why} waiting for {event!r}:\n{tail}")
            if item["event"] == event:
                return item

    def send(self, command: str) -> None:
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def wait(self, timeout_s: float = 10.0) -> int:
        return self.proc.wait(timeout_s)


def host_role(lab: NatLab, side: str = "h", scene_mb: float = 0.2,
              relay_grace: float = 1.0) -> Role:
    """The sharing host in lan-`side`, `scene_mb` MB of random scene (ICE prefers direct pairs:
    ice_policy, applied by the transport)."""
    args = ["host", "--mailbox", lab.mailbox_url, "--address", lab.lan_addr(side),
            "--scene-mb", str(scene_mb), "--relay-grace", str(relay_grace)]
    return Role(lab, f"lan-{side}", args + [a for s in lab.ice_specs() for a in ("--ice", s)],
                f"host-{side}")


def viewer_cache(lab: NatLab, name: str) -> Path:
    return lab.work / f"out-{name}" / ".cache"


def viewer_role(lab: NatLab, side: str, code: str, name: str, cache: Path | None = None,
                relay_grace: float = 1.0) -> Role:
    """A viewer in lan-`side`; `cache`: a scene cache folder to use (default its own, empty)."""
    args = ["viewer", code, "--name", name, "--mailbox", lab.mailbox_url,
            "--relay-grace", str(relay_grace),
            "--address", lab.lan_addr(side), "--out", str(lab.work / f"out-{name}"),
            "--cache", str(cache or viewer_cache(lab, name))]
    return Role(lab, f"lan-{side}", args + [a for s in lab.ice_specs() for a in ("--ice", s)],
                name)


def latencies_ms(host_report: dict, viewer_report: dict) -> list[float]:
    """Host send -> viewer ShowPose, ms, for every (epoch, seq) the host sent and it showed."""
    sent = {(e, s): t for e, s, t in host_report["sent"]}
    return [(t - sent[(e, s)]) * 1e3 for e, s, t in viewer_report["shown"] if (e, s) in sent]


# ---------------------------------------------------------------- proposed for transport.py


# ---------------------------------------------------------------- roles (inside a namespace)


def _say(event: str, **data) -> None:
    print(json.dumps({"event": event, **data}), flush=True)


def _link_info(link) -> dict:
    """The nominated pair, the ICE servers aioice was given and the candidate types gathered."""
    pair = link.selected_pair()
    conn = link._ice()
    return {"pair": None if pair is None else [list(pair[0]), list(pair[1]), pair[2], pair[3]],
            "ice_servers": [list(s) if s else None for s in link.ice_servers_in_use() or ()],
            "gathered": sorted({c.type for c in conn.local_candidates}) if conn else []}


async def _commands():
    """Lines from stdin, as an async iterator (the driver's commands)."""
    import asyncio
    reader = asyncio.StreamReader()
    await asyncio.get_running_loop().connect_read_pipe(
        lambda: asyncio.StreamReaderProtocol(reader), sys.stdin)
    while line := await reader.readline():
        yield line.decode().strip()


async def _mailbox_role(a) -> int:
    import asyncio

    from cloudstudio.editor.session.signalling import in_reactor, reactor

    def listen():
        from wormhole_mailbox_server.database import create_channel_db
        from wormhole_mailbox_server.server import make_server
        from wormhole_mailbox_server.web import make_web_server
        server = make_server(create_channel_db(":memory:"))
        server.startService()
        return reactor().listenTCP(a.port, make_web_server(server, log_requests=False),
                                   interface=a.listen)
    await in_reactor(listen)
    _say("ready", url=f"ws://{a.listen}:{a.port}/v1")
    await asyncio.Event().wait()  # until the driver terminates this process
    return 0


def _transport(a):
    from cloudstudio.editor.session.transport import ice_servers
    from cloudstudio.editor.session.transport import TransportConfig
    return TransportConfig(ice_servers=ice_servers(a.ice), host_addresses=(a.address,),
                           open_timeout_s=10.0, relay_grace_s=a.relay_grace)


async def _host_role(a) -> int:
    """Share a random scene; stream poses at 60 Hz; commands: `churn`, `stop`."""
    import asyncio
    import tempfile

    from cloudstudio.editor.session.codec import Pose
    from cloudstudio.editor.session.machines import BytesScene
    from cloudstudio.editor.session.package import pack_scene
    from cloudstudio.editor.session.runtime import HostSession, Invited, InviteFailed
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "model").mkdir()
        (Path(tmp) / "project.json").write_text('{"schema": 1}')
        (Path(tmp) / "model" / "checkpoint.pt").write_bytes(os.urandom(int(a.scene_mb * 1e6)))
        scene = BytesScene(pack_scene(tmp), "natlab")
    burned: list[str] = []

    def on(e) -> None:
        if isinstance(e, Invited):
            _say("code", code=e.code)
        elif isinstance(e, InviteFailed):
            burned.append(e.code)
            _say("burned", code=e.code)
    host = HostSession(scene, mailbox_url=a.mailbox, transport=_transport(a), on_effect=on,
                       reinvite=True)
    host.start()
    sent: list[tuple[int, int, float]] = []
    stop = asyncio.Event()

    async def stream() -> None:
        x, next_t = 0.0, time.monotonic()
        while not stop.is_set():
            x += 0.001
            if host.machine.leader == host.machine.name:
                t = time.monotonic()
                host.local_pose(Pose(0, 0, 0, (x, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), 500.0, 500.0,
                                     320.0, 240.0, 640, 480))
                sent.append((host.machine.epoch, host.machine._seq, t))
            next_t += 1 / 60
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))
    streamer = asyncio.ensure_future(stream())
    await host.invite()
    churned: list[int] = []
    async for cmd in _commands():
        if cmd == "churn":  # hand control to each viewer and back, 50 ms apart
            for name in [s.name for s in host.machine.slots.values() if s.name]:
                host.grant_to(name)
                churned.append(host.machine.epoch)
                await asyncio.sleep(0.05)
                host.take_control()
                churned.append(host.machine.epoch)
                await asyncio.sleep(0.05)
            _say("churned", epochs=churned)
        elif cmd == "stop":
            break
    links = {p: _link_info(link) for p, link in host.links.items()}
    stop.set()
    await streamer
    await host.stop()
    _say("report", sent=sent, burned=burned, offers_received=host.offers_received,
         links=links, churned=churned, scene_bytes=scene.size_bytes)
    return 0


async def _viewer_role(a) -> int:
    """Join with the code; report poses; commands: `sever` (cut the link, time the rejoin),
    `leave`. Ends by itself when the host ends the session."""
    import asyncio

    from cloudstudio.editor.session.machines import LeaderChanged, SceneProgress, SceneReady, ShowPose
    from cloudstudio.editor.session.runtime import SceneCache, ViewerSession
    from cloudstudio.editor.session.signalling import WrongCodeError
    from cloudstudio.editor.session.viewer_machine import TERMINAL
    shown: list[tuple[int, int, float]] = []
    info: dict = {"leaders": [], "scene": {}}

    def on(e) -> None:
        now = time.monotonic()
        if isinstance(e, ShowPose):
            shown.append((e.pose.epoch, e.pose.seq, now))
            if len(shown) == 1:
                info["first_pose_s"] = now - t0
                info.update(_link_info(viewer.current_link()))
                _say("first_pose", **{k: info[k] for k in ("first_pose_s", "pair")})
        elif isinstance(e, LeaderChanged):
            info["leaders"].append(e.epoch)
        elif isinstance(e, SceneProgress):
            info["scene"].setdefault("start", now)
        elif isinstance(e, SceneReady):
            info["scene"]["end"] = now
    viewer = ViewerSession(a.code, name=a.name, mailbox_url=a.mailbox, transport=_transport(a),
                           cache=SceneCache(a.cache), out_dir=a.out, on_effect=on)
    t0 = time.monotonic()
    try:
        await viewer.join()
    except WrongCodeError as exc:
        _say("report", error=f"WrongCodeError: {exc}", seconds=time.monotonic() - t0,
             attempts=viewer.attempt, links=len(viewer.links), shown=shown)
        return 2

    async def commands() -> None:
        async for cmd in _commands():
            if cmd == "sever":
                viewer.current_link().sever()
                t_cut, n = time.monotonic(), len(shown)
                while viewer.machine.state.value == "following":  # a pose in flight may land
                    n = len(shown)
                    await asyncio.sleep(0.005)
                while len(shown) <= n:
                    await asyncio.sleep(0.005)
                info["rejoin_s"] = time.monotonic() - t_cut
                _say("rejoined", seconds=info["rejoin_s"],
                     pair=_link_info(viewer.current_link())["pair"])
            elif cmd == "leave":
                return
    reader = asyncio.ensure_future(commands())
    while not reader.done() and viewer.machine.state not in TERMINAL:
        if viewer.current_link() is not None:  # the pair in use last, before the session ends
            info["final"] = _link_info(viewer.current_link())
        await asyncio.sleep(0.05)
    reader.cancel()
    await viewer.leave()
    _say("report", shown=shown, attempts=viewer.attempt, state=viewer.machine.state.value, **info)
    return 0


def main(argv: list[str]) -> int:
    import argparse
    import asyncio
    import logging
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format="%(relativeCreated)7.0f ms %(name)s %(message)s")
    p = argparse.ArgumentParser(prog="natlab", description="a NAT lab role (run by the driver)")
    sub = p.add_subparsers(dest="role", required=True)
    m = sub.add_parser("mailbox")
    m.add_argument("--listen", required=True)
    m.add_argument("--port", type=int, required=True)
    for name in ("host", "viewer"):
        r = sub.add_parser(name)
        if name == "viewer":
            r.add_argument("code")
            r.add_argument("--name", required=True)
            r.add_argument("--out", required=True)
            r.add_argument("--cache", required=True, help="scene cache folder")
        else:
            r.add_argument("--scene-mb", type=float, default=0.2)
        r.add_argument("--mailbox", required=True)
        r.add_argument("--address", required=True, help="the only host candidate address")
        r.add_argument("--ice", action="append", required=True)
        r.add_argument("--relay-grace", type=float, default=1.0,
                       help="seconds relay pairs wait for direct ones (0: aioice as it is)")
    a = p.parse_args(argv)
    role = {"mailbox": _mailbox_role, "host": _host_role, "viewer": _viewer_role}[a.role]
    return asyncio.run(role(a))


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
