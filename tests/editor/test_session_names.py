"""Viewer identity: a random client id, names as cleaned unique labels (names.py, host_machine,
viewer_machine). Event-log tests with the same fakes as test_session_machines (exact effects)."""

from __future__ import annotations

import hashlib

import pytest

from cloudstudio.editor.session.codec import (CLIENT_ID_BYTES, PROTOCOL_VERSION, ControlState,
                                              Hello, RequestControl, Role, SceneHave, Welcome,
                                              decode, encode)
from cloudstudio.editor.session.host_machine import HostMachine, SlotState
from cloudstudio.editor.session.machines import (BytesScene, CloseConnection, Connected, GrantTo,
                                                 Join, LeaderChanged, Lost, Notify, Received,
                                                 SendTo, SessionConfig, Share)
from cloudstudio.editor.session.names import (MAX_NAME_BYTES, MAX_NAME_CHARS, clean_name,
                                              unique_name)
from cloudstudio.editor.session.viewer_machine import ViewerMachine, ViewerState

DATA = bytes(range(256)) * 10
SHA = hashlib.sha256(DATA).digest()
P, V = PROTOCOL_VERSION, Role.VIEWER
ID1, ID2, ID3 = (bytes([k]) * CLIENT_ID_BYTES for k in (1, 2, 3))


class Clock:
    t = 1000

    def __call__(self) -> int:
        return self.t


def host_machine() -> HostMachine:
    host = HostMachine("host", BytesScene(DATA, "room"), Clock(), SessionConfig(),
                       lambda name: True)
    host.handle(Share())
    return host


def join(host: HostMachine, conn: str, name: str, client_id: bytes) -> list:
    """Connect + Hello + SceneHave (scene cached); returns the Hello's effects."""
    host.handle(Connected(conn))
    effects = host.handle(Received(conn, Hello(P, name, V, client_id)))
    host.handle(Received(conn, SceneHave(SHA)))
    return effects


def labels(host: HostMachine) -> dict[str, str]:
    return {s.peer: s.name for s in host.slots.values()}


# ------------------------------------------------------------------ cleaning names
@pytest.mark.parametrize("raw,shown", [
    ("Ana", "Ana"),
    ("  Ana \t  Lopez  ", "Ana Lopez"),
    ("\uff21\uff4e\uff41", "Ana"),  # full-width letters fold under NFKC
    ("A\u202ena", "Ana"),  # RIGHT-TO-LEFT OVERRIDE
    ("A\u2066n\u2069a", "Ana"),  # bidi isolates
    ("A\u200bn\u200da\ufeff", "Ana"),  # zero-width space, joiner, BOM
    ("Ana\u00ad", "Ana"),  # soft hyphen (a format character)
    ("Jose\u0301", "Jos\u00e9"),  # decomposed accent composes
    ("a" + "\u0301" * 40, "\u00e1\u0301\u0301"),  # NFKC composes one; 2 more marks at most
    ("\u202e\u200b", "viewer"),  # nothing left: the fallback
    ("", "viewer"),
    ("x" * 100, "x" * MAX_NAME_CHARS),
])
def test_clean_name(raw, shown):
    assert clean_name(raw) == shown


def test_clean_name_fits_the_wire_with_a_suffix():
    name = clean_name("\U0001f600" * 40)  # 4 UTF-8 bytes each
    assert len(name.encode()) <= MAX_NAME_BYTES
    many = unique_name(name, [name] + [f"{name[:-3]} ({n})" for n in range(2, 20)])
    assert len(many.encode()) <= MAX_NAME_BYTES and many.endswith(")")
    Hello(P, many, V, ID1)  # the codec takes it


def test_unique_name_numbers_repeats_case_insensitively():
    assert unique_name("Ana", []) == "Ana"
    assert unique_name("Ana", ["ana"]) == "Ana (2)"
    assert unique_name("Ana", ["Ana", "Ana (2)", "Bo"]) == "Ana (3)"


# ------------------------------------------------------------------ the codec
def test_hello_carries_the_client_id_and_welcome_the_label():
    assert encode(Hello(P, "ana", V, ID1)) == bytes.fromhex(
        "c5 02 01 0200 02" + "01" * 16 + "03 616e61")
    assert decode(encode(Welcome("Ana (2)"))) == Welcome("Ana (2)")


# ------------------------------------------------------------------ the host
def test_two_viewers_with_one_name_get_two_labels_and_both_stay():
    host = host_machine()
    first = join(host, "c1", "Ana", ID1)
    second = join(host, "c2", "Ana", ID2)
    assert first[1:3] == [SendTo("c1", Hello(P, "host", Role.HOST, bytes(16))),
                          SendTo("c1", Welcome("Ana"))]
    assert second[1:3] == [SendTo("c2", Hello(P, "host", Role.HOST, bytes(16))),
                           SendTo("c2", Welcome("Ana (2)"))]
    assert not any(isinstance(e, CloseConnection) for e in first + second)
    assert labels(host) == {"c1": "Ana", "c2": "Ana (2)"}
    assert all(s.state is SlotState.STREAMING for s in host.slots.values())


def test_sixteen_default_names_never_evict_each_other():
    host = host_machine()
    for k in range(16):
        effects = join(host, f"c{k}", "viewer", bytes([k + 1]) * CLIENT_ID_BYTES)
        assert not any(isinstance(e, CloseConnection) for e in effects)
    assert sorted(labels(host).values()) == sorted(
        ["viewer"] + [f"viewer ({n})" for n in range(2, 17)])
    assert len(host.slots) == 16


def test_a_copied_name_takes_neither_the_place_nor_the_control():
    host = host_machine()
    join(host, "c1", "Ana", ID1)
    host.handle(Received("c1", RequestControl(1)))  # policy grants: Ana leads at epoch 2
    assert (host.leader, host.epoch) == ("Ana", 2)
    effects = join(host, "c2", "Ana", ID2)  # an impostor asks for the same name
    assert (host.leader, host.epoch) == ("Ana", 2)  # control unchanged
    assert not any(isinstance(e, (CloseConnection, LeaderChanged)) for e in effects)
    assert labels(host) == {"c1": "Ana", "c2": "Ana (2)"}


def test_the_host_name_is_a_label_too():
    host = host_machine()
    join(host, "c1", "host", ID1)
    join(host, "c2", "Ho\u200bst", ID2)
    assert labels(host) == {"c1": "host (2)", "c2": "Host (3)"}


def test_a_rejoin_is_known_by_its_client_id_and_keeps_its_label():
    host = host_machine()
    join(host, "c1", "Ana", ID1)
    join(host, "c2", "Ana", ID2)
    host.handle(Lost("c2"))
    assert host.slots["c2"].state is SlotState.DISCONNECTED
    join(host, "c3", "Ana", ID3)  # a third Ana while the second is away: its label stays taken
    host.handle(Connected("c4"))
    effects = host.handle(Received("c4", Hello(P, "Someone else", V, ID2)))  # the second Ana
    assert SendTo("c4", Welcome("Ana (2)")) in effects
    assert host.handle(Received("c4", SceneHave(SHA)))[-1] == Notify("rejoined", ("Ana (2)",))
    assert labels(host) == {"c1": "Ana", "c3": "Ana (3)", "c4": "Ana (2)"}


def test_grant_to_a_label():
    host = host_machine()
    join(host, "c1", "Ana", ID1)
    join(host, "c2", "Ana", ID2)
    host.handle(GrantTo("Ana (2)"))
    assert host.leader == "Ana (2)"


# ------------------------------------------------------------------ the viewer
def test_a_viewer_leads_by_its_label_not_its_asked_name():
    viewer = ViewerMachine("Ana", Clock(), type("C", (), {"has": lambda self, sha: True})(),
                           client_id=ID2)
    viewer.handle(Join())
    assert viewer.handle(Connected("c1")) == [SendTo("c1", Hello(P, "Ana", V, ID2))]
    viewer.handle(Received("c1", Hello(P, "host", Role.HOST, bytes(16))))
    viewer.handle(Received("c1", Welcome("Ana (2)")))
    viewer.handle(Received("c1", BytesScene(DATA, "room").offer()))
    viewer.handle(Received("c1", ControlState(2, "Ana")))  # the other Ana leads
    assert viewer.state is ViewerState.FOLLOWING
    viewer.handle(Received("c1", ControlState(3, "Ana (2)")))
    assert viewer.state is ViewerState.LEADING


def test_viewers_make_distinct_random_ids():
    ids = {ViewerMachine("v", Clock(), None).client_id for _ in range(50)}
    assert len(ids) == 50 and all(len(i) == CLIENT_ID_BYTES for i in ids)


def test_a_viewer_shows_peer_names_cleaned():
    viewer = ViewerMachine("Ana", Clock(), type("C", (), {"has": lambda self, sha: True})(),
                           client_id=ID2)
    viewer.handle(Join())
    viewer.handle(Connected("c1"))
    viewer.handle(Received("c1", Hello(P, "Ho\u202est", Role.HOST, bytes(16))))
    viewer.handle(Received("c1", Welcome("Ana")))
    viewer.handle(Received("c1", BytesScene(DATA, "room").offer()))
    effects = viewer.handle(Received("c1", ControlState(2, "B\u200bo\u2067")))
    assert Notify("following", ("Bo",)) in effects and viewer.host_name == "Host"
