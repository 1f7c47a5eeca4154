"""ICE candidate-pair policy: prefer hole-punched direct paths over the TURN relay.

A process-wide, idempotent patch of aioice (it offers no hook for this). Applied by every
PeerLink (transport.py) with TransportConfig.relay_grace_s, so `cloudstudio host` / `join` behave
as the NAT lab measured; the lab's roles apply it too.
"""

from __future__ import annotations


def prefer_direct_pairs(grace_s: float = 1.0) -> None:
    """Make aioice check relay pairs only after `grace_s` while direct pairs are pending.

    Measured in this lab (cone NAT to cone NAT, both with TURN configured): aiortc's offerer
    is ICE-controlling and nominates aggressively, so the FIRST pair to succeed wins and the
    remaining checks are cancelled. The first direct check of each side usually meets the
    peer's NAT before the peer has sent anything (dropped, as a real NAT does), its
    retransmission comes 0.5 s later (aioice RETRY_RTO), and aioice does not restart an
    In-Progress check when the peer's check arrives (RFC 8445 7.3.1.4); meanwhile the relay
    pair succeeds within milliseconds, so 4 runs in 8 settled on TURN although hole punching
    worked (8 in 8 direct with this patch). Two changes: relay checks wait up to `grace_s`
    while direct pairs are pending (a relay-only path, symmetric NAT, opens up to `grace_s`
    later), and an incoming check restarts our in-progress check on the same pair (RFC 8445
    7.3.1.4), which saves the 0.5 s retransmission. Process-wide and idempotent; grace_s <= 0
    does nothing (aioice as it is).
    """
    import asyncio

    from aioice import ice
    if grace_s <= 0 or getattr(ice.Connection.check_start, "_cloudstudio", False):
        return
    original, State = ice.Connection.check_start, ice.CandidatePair.State

    def relayed(pair) -> bool:
        return "relay" in (pair.local_candidate.type, pair.remote_candidate.type)

    async def check_start(self, pair) -> None:
        loop = asyncio.get_running_loop()
        t0 = self.__dict__.setdefault("_cloudstudio_first_check", loop.time())
        if relayed(pair):
            # In progress while waiting, so the 20 ms pacing loop moves on to other pairs.
            self.check_state(pair, State.IN_PROGRESS)
            while loop.time() < t0 + grace_s and not self._nominated and any(
                    p.state in (State.FROZEN, State.WAITING, State.IN_PROGRESS)
                    and not relayed(p) for p in self._check_list):
                await asyncio.sleep(0.02)
        await original(self, pair)
    original_incoming = ice.Connection.check_incoming

    def check_incoming(self, message, addr, protocol) -> None:
        # RFC 8445 7.3.1.4: the peer's check just came through, so the path is open now:
        # restart our own in-progress check on that pair rather than wait for its retry.
        for pair in self._check_list:
            if (pair.protocol is protocol and pair.remote_addr == addr and not relayed(pair)
                    and pair.state == State.IN_PROGRESS and pair.task is not None):
                pair.task.cancel()
                pair.task = None
                self.check_state(pair, State.WAITING)
        original_incoming(self, message, addr, protocol)
    check_start._cloudstudio = True
    ice.Connection.check_start = check_start
    ice.Connection.check_incoming = check_incoming
