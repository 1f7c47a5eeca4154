"""Session transport: one aiortc RTCPeerConnection per viewer, two negotiated data channels.

Channels (negotiated on both sides with fixed ids, so neither waits for a 'datachannel' event):
- id 0 "control": reliable and ordered; every message except poses (Hello, control, scene
  chunks, pings). Scene chunks go before pose streaming (machines' protocol), never during it.
- id 1 "pose": unordered, maxRetransmits=0: a late pose is worthless, a lost one is replaced
  16.7 ms later; machines.PoseFilter drops stale and reordered ones.

ICE servers are always passed explicitly (TransportConfig.ice_servers): aiortc with
``iceServers=None`` silently uses stun.l.google.com, so this module refuses None. ``[]`` means
host candidates only. Gathering is not trickled: setLocalDescription waits for every candidate
and the SDP carries them (one offer, one answer through the wormhole).

aioice never offers 127.0.0.1 as a host candidate (aioice.ice.get_host_addresses skips it).
``TransportConfig.host_addresses`` overrides that function process-wide for the duration of the
program (``restrict_host_addresses``): ``("127.0.0.1",)`` makes loopback tests and benchmarks
talk only over lo, never over this machine's other interfaces. It is process-wide because aioice
reads the module function during gathering; every link in a process uses the same setting.

DTLS is capped at 1.2 (``_cap_dtls_at_1_2``): with OpenSSL 4.x (cryptography 51) the DTLS 1.3
ClientHello does not survive aiortc's 1500-byte BIO reads; see that function.

App-level timeout: ``opened(timeout_s)`` raises TimeoutError, because ICE can sit in 'checking'
for ever (aioice's own failure takes ~30 s or more).

Thread affinity: everything runs on the asyncio loop that created the link. Incoming messages
are held until ``start_delivery`` so the owner can register the connection first (a Hello can
arrive in the same loop iteration as the channel's open event).
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass, field
from typing import Callable, Sequence

log = logging.getLogger("cloudstudio.session.transport")


@dataclass(frozen=True)
class IceServer:
    """One STUN or TURN server, e.g. IceServer("turn:10.0.0.1:3478", "user", "secret")."""

    urls: str
    username: str | None = None
    credential: str | None = None


@dataclass(frozen=True)
class TransportConfig:
    ice_servers: tuple[IceServer, ...] = ()
    host_addresses: tuple[str, ...] | None = None  # None: aioice's own choice of interfaces
    relay_only: bool = False  # force TURN (tests of the relay path)
    open_timeout_s: float = 8.0
    # relay pairs wait this long while direct ones are pending (ice_policy; 0: aioice as it is)
    relay_grace_s: float = 1.0


_PATCHED: list[tuple[str, ...]] = []
DTLS1_2_VERSION = 0xFEFD  # OpenSSL's constant; pyOpenSSL does not export it


def _cap_dtls_at_1_2() -> None:
    """Make aiortc's DTLS contexts stop at DTLS 1.2 (idempotent, process-wide).

    Measured here: cryptography 51 bundles OpenSSL 4.1, whose DTLS 1.3 ClientHello carries an
    ML-KEM key share (~1.8 kB). aiortc flushes its BIO in 1500-byte reads, which cuts that
    datagram in two; the peer drops both halves and the handshake times out ("DTLS handling
    timeout") although ICE completed. DTLS 1.2 (the WebRTC baseline, all browsers speak it)
    has a ClientHello of ~200 bytes.
    """
    from aiortc.rtcdtlstransport import RTCCertificate
    if getattr(RTCCertificate._create_ssl_context, "_cloudstudio", False):
        return
    original = RTCCertificate._create_ssl_context

    def create(self, srtp_profiles):
        ctx = original(self, srtp_profiles)
        ctx.set_max_proto_version(DTLS1_2_VERSION)
        return ctx
    create._cloudstudio = True
    RTCCertificate._create_ssl_context = create


def restrict_host_addresses(addresses: Sequence[str]) -> None:
    """Make aioice gather host candidates only on `addresses` (this whole process)."""
    import aioice.ice
    fixed = tuple(addresses)
    if _PATCHED and _PATCHED[0] != fixed:
        raise RuntimeError(f"host addresses already restricted to {_PATCHED[0]} in this process")
    if not _PATCHED:
        aioice.ice.get_host_addresses = lambda use_ipv4, use_ipv6: list(fixed)
        _PATCHED.append(fixed)


def _rtc_configuration(config: TransportConfig):
    from aiortc import RTCConfiguration, RTCIceServer
    if config.ice_servers is None:
        raise ValueError("ice_servers must be a list ([] for none): None means a public server")
    servers = [RTCIceServer(urls=s.urls, username=s.username, credential=s.credential)
               for s in config.ice_servers]
    kw = {}
    if config.relay_only:
        from aiortc.rtcconfiguration import RTCIceTransportPolicy
        kw["iceTransportPolicy"] = RTCIceTransportPolicy.RELAY
    return RTCConfiguration(iceServers=servers, **kw)


@dataclass
class LinkStats:
    sent: int = 0
    received: int = 0
    opened_at: float | None = None
    extra: dict = field(default_factory=dict)


class PeerLink:
    """One peer connection with its control and pose channels (either role)."""

    def __init__(self, config: TransportConfig, on_message: Callable[[bytes], None],
                 on_lost: Callable[[], None]) -> None:
        from aiortc import RTCPeerConnection
        _cap_dtls_at_1_2()
        if not config.relay_only:
            from cloudstudio.editor.session.ice_policy import prefer_direct_pairs
            prefer_direct_pairs(config.relay_grace_s)
        if config.host_addresses is not None:
            restrict_host_addresses(config.host_addresses)
        self.config = config
        self._on_message, self._on_lost = on_message, on_lost
        self.pc = RTCPeerConnection(_rtc_configuration(config))
        self.control = self.pc.createDataChannel("control", negotiated=True, id=0)
        self.pose = self.pc.createDataChannel("pose", ordered=False, maxRetransmits=0,
                                              negotiated=True, id=1)
        self._open = asyncio.Event()
        self._held: list[bytes] | None = []
        self._lost = False
        self.stats = LinkStats()
        for ch in (self.control, self.pose):
            ch.on("open", self._check_open)
            ch.on("message", self._receive)
            ch.on("close", self._gone)
        self.pc.on("connectionstatechange", self._state_changed)

    # ------------------------------------------------------------- negotiation
    async def offer(self) -> str:
        await self.pc.setLocalDescription(await self.pc.createOffer())
        return self.pc.localDescription.sdp

    async def accept(self, offer_sdp: str) -> str:
        from aiortc import RTCSessionDescription
        await self.pc.setRemoteDescription(RTCSessionDescription(offer_sdp, "offer"))
        await self.pc.setLocalDescription(await self.pc.createAnswer())
        return self.pc.localDescription.sdp

    async def finish(self, answer_sdp: str) -> None:
        from aiortc import RTCSessionDescription
        await self.pc.setRemoteDescription(RTCSessionDescription(answer_sdp, "answer"))

    async def opened(self, timeout_s: float | None = None) -> None:
        """Wait for both channels to open (TimeoutError after timeout_s: ICE may hang)."""
        await asyncio.wait_for(self._open.wait(), timeout_s or self.config.open_timeout_s)

    # ------------------------------------------------------------- data
    def start_delivery(self) -> None:
        held, self._held = self._held, None
        for data in held or ():
            self._on_message(data)

    def send(self, data: bytes, pose: bool = False) -> None:
        ch = self.pose if pose else self.control
        if ch.readyState != "open":
            return  # a dying link: the machines notice through Lost or liveness
        ch.send(data)
        self.stats.sent += 1

    def buffered_bytes(self) -> int:
        return self.control.bufferedAmount

    async def close(self, notify: bool = False) -> None:
        """Close the connection; `notify`: still report it as lost to the owner."""
        if not notify:
            self._lost = True
        await self.pc.close()

    def sever(self) -> None:
        """Test hook: cut this link like a pulled cable (drop every datagram both ways, send
        no close); both sides must notice through their liveness timeouts."""
        conn = self._ice()
        for proto in list(getattr(conn, "_protocols", ())):
            proto.datagram_received = lambda data, addr: None
            proto.transport.sendto = lambda *args, **kw: None

    def _ice(self):
        """aioice's Connection under the SCTP transport (None before negotiation)."""
        sctp = self.pc.sctp
        return None if sctp is None else sctp.transport.transport.iceGatherer._connection

    def ice_servers_in_use(self) -> tuple | None:
        """(stun_server, turn_server) aioice was given: tests check that nothing is public."""
        conn = self._ice()
        return None if conn is None else (conn.stun_server, conn.turn_server)

    def selected_pair(self) -> tuple[tuple, tuple, str, str] | None:
        """(local addr, remote addr, local type, remote type) of the nominated pair, if any."""
        conn = self._ice()
        for pair in (getattr(conn, "_nominated", {}) or {}).values():
            return (pair.local_addr, pair.remote_addr, pair.local_candidate.type,
                    pair.remote_candidate.type)
        return None

    # ------------------------------------------------------------- callbacks
    def _check_open(self) -> None:
        if self.control.readyState == "open" and self.pose.readyState == "open":
            if not self._open.is_set():
                self.stats.opened_at = asyncio.get_running_loop().time()
                self._open.set()

    def _receive(self, data) -> None:
        if not isinstance(data, (bytes, bytearray)):
            data = b""  # text frames are not part of the protocol: the codec rejects them
        self.stats.received += 1
        if self._held is not None:
            self._held.append(bytes(data))
        elif not self._lost:
            self._on_message(bytes(data))

    def _state_changed(self) -> None:
        if self.pc.connectionState in ("failed", "closed"):
            self._gone()

    def _gone(self) -> None:
        if not self._lost:
            self._lost = True
            self._on_lost()


DEFAULT_ICE = ("stun:stun.l.google.com:19302",)


def ice_servers(specs: list[str] | None) -> tuple:
    """--ice specs ("stun:host:port", "turn:host:port?user=u&password=p", or ["none"]) -> IceServer
    tuple; None or [] gives DEFAULT_ICE. InputError for anything else."""
    from urllib.parse import parse_qs, urlsplit
    specs = list(DEFAULT_ICE) if not specs else specs
    if specs == ["none"]:
        return ()
    out = []
    for spec in specs:
        base, _, query = spec.partition("?")
        q = parse_qs(query)
        if not base.startswith(("stun:", "turn:", "turns:")) or not urlsplit(base).scheme:
            from cloudstudio.io.errors import InputError
            raise InputError(f"--ice {spec!r} is not a stun:/turn: URL.",
                             "Write e.g. stun:host:3478 or turn:host:3478?user=u&password=p.")
        out.append(IceServer(base, q.get("user", [None])[0], q.get("password", [None])[0]))
    return tuple(out)
