"""`cloudstudio host` and `cloudstudio join` (argparse wiring; `cloudstudio bench session` is
registered by bench/cli.py).

cli.py calls ``add_parsers(sub)`` with its top-level subparsers. Import-light: aiortc and
Twisted load only when a command runs.

Network defaults: the mailbox is magic-wormhole's public one and ICE uses the public STUN server
below, unless --mailbox / --ice (repeatable; "none" for host candidates only) say otherwise;
a TURN server is given as ``turn:HOST:PORT?user=NAME&password=SECRET``.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
from pathlib import Path

from .transport import DEFAULT_ICE, ice_servers  # noqa: F401  (DEFAULT_ICE: the --ice default)


def _transport(args):
    from .transport import TransportConfig
    hosts = ("127.0.0.1",) if args.loopback else None
    return TransportConfig(ice_servers=ice_servers(args.ice), host_addresses=hosts)


def _print_effect(e) -> None:
    from .machines import Notify
    from .runtime import InviteFailed, Invited
    if isinstance(e, Invited):
        print(f"Session code: {e.code}", flush=True)
    elif isinstance(e, InviteFailed):
        print(f"Code {e.code} was used with a wrong code and is burned: {e.reason}", flush=True)
    elif isinstance(e, Notify):
        print(e.text(), flush=True)


def cmd_host(args: argparse.Namespace) -> int:
    from .machines import BytesScene
    from .package import pack_scene
    from .runtime import HostSession
    scene = BytesScene(pack_scene(Path(args.project)), Path(args.project).name[:128] or "scene")

    async def run() -> None:
        import signal
        host = HostSession(scene, mailbox_url=args.mailbox, transport=_transport(args),
                           on_effect=_print_effect, reinvite=True)
        host.start()
        await host.invite()
        done = asyncio.Event()
        asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, done.set)
        try:
            if args.orbit:
                await _orbit(host, done)
            await done.wait()  # until Ctrl-C or SIGTERM
        finally:
            await host.stop()

    try:
        asyncio.run(run())
    except KeyboardInterrupt:
        print("Session ended.", file=sys.stderr)
    return 0


async def _orbit(host, done: asyncio.Event) -> None:
    """Headless host camera: circle the origin at radius 2 m, one turn per 10 s, at 60 Hz,
    looking at the origin (OpenCV axes: +z forward, +y down = world -z; world up is +z)."""
    import math
    import numpy as np
    from cloudstudio.io.cameras import rotmat_to_qvec
    from .codec import Pose
    r0 = np.array([[0.0, 0, -1], [1, 0, 0], [0, -1, 0]])  # columns x_c=+y_w, y_c=-z_w, z_c=-x_w
    t0 = asyncio.get_running_loop().time()
    while not done.is_set():
        a = 2 * math.pi * (asyncio.get_running_loop().time() - t0) / 10.0
        rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
        q = rotmat_to_qvec(rz @ r0)
        if host.machine.leader == host.machine.name:
            host.local_pose(Pose(0, 0, 0, (2 * math.cos(a), 2 * math.sin(a), 0.0),
                                 tuple(float(v) for v in q), 500.0, 500.0, 320.0, 240.0,
                                 640, 480))
        await asyncio.sleep(1 / 60)


def cmd_join(args: argparse.Namespace) -> int:
    import json
    from .machines import ShowPose
    from .runtime import JoinFailed, SceneCache, SceneUnpacked, ViewerSession
    from .signalling import check_code
    from .viewer_machine import TERMINAL
    try:
        code = check_code(args.code)
    except ValueError as exc:
        from cloudstudio.io.errors import InputError
        raise InputError(str(exc), "Type the code the host shows, e.g. 7-guitar-sunset.") from exc
    out = Path(args.out)
    log = open(args.follow_log, "a", encoding="utf-8") if args.follow_log else None

    def on(e) -> None:
        if isinstance(e, ShowPose) and log is not None:
            p = e.pose
            log.write(json.dumps({"seq": p.seq, "t_ms": p.t_ms, "epoch": p.epoch,
                                  "position": p.position, "quaternion": p.quaternion,
                                  "fx": p.fx, "fy": p.fy, "cx": p.cx, "cy": p.cy,
                                  "width": p.width, "height": p.height}) + "\n")
        elif isinstance(e, SceneUnpacked):
            print(f"Scene received: {e.folder}", flush=True)
        elif isinstance(e, JoinFailed):
            print(f"Could not join: {e.reason}", flush=True)
        else:
            _print_effect(e)

    async def run() -> int:
        viewer = ViewerSession(code, name=args.name, mailbox_url=args.mailbox,
                               transport=_transport(args), cache=SceneCache(out / ".cache"),
                               out_dir=out, on_effect=on)
        try:
            await viewer.join()
        except Exception:  # noqa: BLE001 - reported through JoinFailed already
            return 2
        try:
            while viewer.machine.state not in TERMINAL:
                await asyncio.sleep(0.2)
        finally:
            await viewer.leave()
        return 0 if viewer.machine.state.value == "closed" else 1

    try:
        return asyncio.run(run())
    except KeyboardInterrupt:
        return 0
    finally:
        if log is not None:
            log.close()


def _net_options(p: argparse.ArgumentParser) -> None:
    from .signalling import PUBLIC_MAILBOX
    p.add_argument("--mailbox", default=PUBLIC_MAILBOX,
                   help=f"magic-wormhole mailbox server URL (default {PUBLIC_MAILBOX})")
    p.add_argument("--ice", action="append", metavar="URL",
                   help="STUN/TURN server (repeatable; 'none' for none; default a public STUN)")
    p.add_argument("--loopback", action="store_true",
                   help="offer only 127.0.0.1 candidates (both sides on this machine)")


def add_parsers(sub) -> None:
    """Add `host` and `join` to cli.py's top-level subparsers."""
    p = sub.add_parser("host", help="share a project: print a session code, run until stopped",
                       description="Share a project's scene: prints a code (like "
                       "7-guitar-sunset) for each viewer to type; a fresh code appears when one "
                       "is used. Runs until Ctrl-C.")
    p.add_argument("project", help="project folder")
    p.add_argument("--orbit", action="store_true",
                   help="headless: move the host camera around the scene (for joiners to follow)")
    _net_options(p)
    p.set_defaults(func=cmd_host)

    p = sub.add_parser("join", help="join a session by its code, receive the scene, follow",
                       description="Join a shared session: receives the scene into --out and "
                       "follows the leader's camera until the host ends the session.")
    p.add_argument("code", help="the code the host shows, e.g. 7-guitar-sunset")
    p.add_argument("--out", required=True, help="folder for the received scene (and its cache)")
    p.add_argument("--follow-log", metavar="FILE",
                   help="append every mirrored pose to FILE as JSON lines")
    p.add_argument("--name", default="viewer", help="the name others see (default viewer)")
    _net_options(p)
    p.set_defaults(func=cmd_join)
