"""Scene packages: deterministic packing, whitelist-only reads, hostile archives refused."""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
import stat
import struct
import tarfile
import zipfile
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cloudstudio.editor.session.package import (SCENE_WHITELIST, PackageError, pack_scene,
                                                unpack_scene)
from cloudstudio.io.errors import InputError

ALLOW = ("project.json", "model/*.json", "model/*.pt", "labels/*.json")


def make_project(root: Path, order: tuple[str, ...] = ("a", "b")) -> Path:
    files = {
        "project.json": b'{"schema": 1}',
        "model/config.json": b'{"preset": "cpu-fast"}',
        "model/step_100.pt": bytes(range(256)) * 300,
        "labels/panoptic.json": b'{"things": []}' * 50,
        "secrets.txt": b"host-only",
        "frames/00000.png": b"png",
    }
    items = list(files.items())
    if order[0] == "b":
        items.reverse()  # a different creation order must not change the bytes
    for rel, data in items:
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
    return root


def zip_of(entries: list[tuple[zipfile.ZipInfo | str, bytes]]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for info, data in entries:
            zf.writestr(info, data)
    return buf.getvalue()


def entry(name: str, mode: int) -> zipfile.ZipInfo:
    info = zipfile.ZipInfo(name)
    info.create_system = 3
    info.external_attr = mode << 16
    return info


def refused(data: bytes, tmp_path: Path, match: str | None, **limits) -> None:
    dest = tmp_path / "out"
    with pytest.raises(PackageError, match=match):
        unpack_scene(data, dest, **limits)
    assert not dest.exists()
    assert [p.name for p in tmp_path.iterdir()] == []  # no temporary folder left behind


# ------------------------------------------------------------------ packing
def test_round_trip_with_hash_check(tmp_path):
    src = make_project(tmp_path / "proj")
    data = pack_scene(src, allow=ALLOW)
    sha = hashlib.sha256(data).hexdigest()
    out = tmp_path / "recv" / "scene"
    out.parent.mkdir()
    names = unpack_scene(data, out, expected_sha256=sha)
    assert names == ["labels/panoptic.json", "model/config.json", "model/step_100.pt",
                     "project.json"]
    for rel in names:
        assert (out / rel).read_bytes() == (src / rel).read_bytes()
        assert stat.S_IMODE((out / rel).stat().st_mode) & 0o111 == 0  # never executable
    assert not (out / "secrets.txt").exists() and not (out / "frames").exists()


def test_packing_is_deterministic(tmp_path):
    a = make_project(tmp_path / "a", order=("a",))
    b = make_project(tmp_path / "b", order=("b",))
    os.utime(b / "project.json", (1_000_000_000, 1_000_000_000))  # other mtimes
    assert pack_scene(a, allow=ALLOW) == pack_scene(b, allow=ALLOW)
    info = zipfile.ZipFile(io.BytesIO(pack_scene(a, allow=ALLOW))).infolist()[0]
    assert info.date_time == (1980, 1, 1, 0, 0, 0) and info.external_attr >> 16 == 0o100644


def test_hash_mismatch_is_refused_before_anything_is_written(tmp_path):
    data = pack_scene(make_project(tmp_path / "p"), allow=ALLOW)
    work = tmp_path / "w"
    work.mkdir()
    refused(data, work, "does not match its hash", expected_sha256=b"\x00" * 32)


def test_default_whitelist_excludes_frames_and_logs():
    assert not any(p.startswith(("frames", "logs")) for p in SCENE_WHITELIST)


def test_default_whitelist_shares_the_model_and_its_proxy_but_not_the_training_snapshot(tmp_path):
    src = tmp_path / "p"
    for name in ("project.json", "model/checkpoint.pt", "model/proxy.npz", "model/preview.pt", "model/config.json"):
        (src / name).parent.mkdir(parents=True, exist_ok=True)
        (src / name).write_bytes(b"x")
    names = zipfile.ZipFile(io.BytesIO(pack_scene(src, allow=SCENE_WHITELIST))).namelist()
    assert sorted(names) == ["model/checkpoint.pt", "model/config.json", "model/proxy.npz", "project.json"]


@pytest.mark.parametrize("request_name", [
    "../../etc/passwd", "/etc/passwd", "model/../../outside.txt", "secrets.txt",
    "frames/00000.png", "C:\\Windows\\win.ini", "model\\config.json", ""])
def test_a_follower_request_can_never_name_a_host_file(tmp_path, request_name):
    src = make_project(tmp_path / "proj")
    (tmp_path / "outside.txt").write_text("host file outside the project")
    with pytest.raises(PackageError):
        pack_scene(src, allow=ALLOW, only=[request_name])


def test_a_request_for_whitelisted_files_gets_only_those(tmp_path):
    src = make_project(tmp_path / "proj")
    data = pack_scene(src, allow=ALLOW, only=["project.json"])
    assert zipfile.ZipFile(io.BytesIO(data)).namelist() == ["project.json"]


@pytest.mark.parametrize("pattern", ["../*", "/etc/*", "model/../../*"])
def test_whitelist_patterns_cannot_escape(tmp_path, pattern):
    with pytest.raises(PackageError):
        pack_scene(make_project(tmp_path / "proj"), allow=[pattern])


def test_symlinks_in_the_project_are_refused(tmp_path):
    src = make_project(tmp_path / "proj")
    secret = tmp_path / "passwd"
    secret.write_text("root:x:0:0")
    (src / "model" / "evil.json").symlink_to(secret)
    with pytest.raises(PackageError, match="symbolic link"):
        pack_scene(src, allow=ALLOW)
    (src / "model" / "evil.json").unlink()
    (src / "labels").rename(tmp_path / "real_labels")
    (src / "labels").symlink_to(tmp_path / "real_labels")  # a linked folder leading outside
    with pytest.raises(PackageError, match="outside the project"):
        pack_scene(src, allow=ALLOW)


def test_package_error_is_a_user_facing_input_error():
    assert issubclass(PackageError, InputError)


# ------------------------------------------------------------------ hostile archives
@pytest.mark.parametrize("name", [
    "../evil.txt", "a/../../evil.txt", "/etc/evil", "C:/evil.txt", "C:evil.txt",
    "a\\..\\evil.txt", "a//b.txt", "./a.txt", "a/./b.txt", "bad\x07name", "dir/"])
def test_path_traversal_and_odd_names_are_refused(tmp_path, name):
    refused(zip_of([("ok.txt", b"fine"), (name, b"evil")]), tmp_path,
            "not a plain relative path|not a regular file")


def test_symlink_entries_are_refused(tmp_path):
    link = entry("model/link", stat.S_IFLNK | 0o777)
    refused(zip_of([(link, b"/etc/passwd")]), tmp_path, "not a regular file")


@pytest.mark.parametrize("kind", [stat.S_IFCHR, stat.S_IFBLK, stat.S_IFIFO, stat.S_IFSOCK,
                                  stat.S_IFDIR])
def test_device_fifo_and_directory_entries_are_refused(tmp_path, kind):
    refused(zip_of([(entry("dev", kind | 0o644), b"")]), tmp_path, "not a regular file")


def test_tar_with_a_hard_link_is_refused(tmp_path):
    # ZIP has no hard links; a tar (which does) is not a scene package at all
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tf:
        info = tarfile.TarInfo("link")
        info.type, info.linkname = tarfile.LNKTYPE, "/etc/passwd"
        tf.addfile(info)
    refused(buf.getvalue(), tmp_path, "damaged")


@pytest.mark.parametrize("names", [("a.txt", "a.txt"), ("A.txt", "a.txt"),
                                   ("caf\u00e9.txt", "cafe\u0301.txt"), ("a", "a/b")])
def test_duplicate_and_colliding_names_are_refused(tmp_path, names):
    same = names[0] == names[1]
    with pytest.warns(UserWarning, match="Duplicate name") if same else contextlib.nullcontext():
        data = zip_of([(n, b"x") for n in names])
    refused(data, tmp_path, "two entries|both a file and a folder")


def test_too_many_files_and_too_many_bytes_are_refused(tmp_path):
    many = zip_of([(f"f{i}.txt", b"x") for i in range(11)])
    refused(many, tmp_path, "11 entries, over the limit of 10", max_files=10)
    big = zip_of([("a.bin", os.urandom(3000)), ("b.bin", os.urandom(3000))])
    refused(big, tmp_path, "6000 bytes, over 5000", max_total_bytes=5000)


def test_zip_bomb_ratio_is_refused(tmp_path):
    bomb = zip_of([("zeros.bin", bytes(4 << 20))])  # 4 MiB of zeros deflate ~1000:1
    refused(bomb, tmp_path, "zip bomb", max_ratio=100)


def _patch_central_sizes(data: bytes, uncompressed: int) -> bytes:
    """Rewrite the first central-directory entry's declared uncompressed size."""
    at = data.index(b"PK\x01\x02") + 24  # central header: signature .. offset 24 = size
    return data[:at] + struct.pack("<I", uncompressed) + data[at + 4:]


def test_declared_size_smaller_than_actual_is_refused(tmp_path):
    payload = os.urandom(50_000)
    data = _patch_central_sizes(zip_of([("a.bin", payload)]), 100)
    refused(data, tmp_path, "damaged|larger than declared")


def test_declared_size_larger_than_actual_is_refused(tmp_path):
    data = _patch_central_sizes(zip_of([("a.bin", os.urandom(1000))]), 5000)
    refused(data, tmp_path, "damaged|shorter than declared")


def test_failure_midway_leaves_nothing(tmp_path):
    # a.txt is fine and is extracted first; b.bin's forged size fails only while extracting
    data = zip_of([("a.txt", b"written before the bad entry fails"), ("b.bin", os.urandom(4000))])
    second = data.index(b"PK\x01\x02", data.index(b"PK\x01\x02") + 4) + 24
    data = data[:second] + struct.pack("<I", 10) + data[second + 4:]
    assert zipfile.ZipFile(io.BytesIO(data)).infolist()[1].file_size == 10
    refused(data, tmp_path, "damaged|larger than declared")


def test_existing_destination_and_garbage_are_refused(tmp_path):
    data = zip_of([("a.txt", b"x")])
    (tmp_path / "out").mkdir()
    with pytest.raises(PackageError, match="exists already"):
        unpack_scene(data, tmp_path / "out")
    (tmp_path / "out").rmdir()
    refused(b"not a zip at all", tmp_path, "damaged")


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 400), st.integers(0, 255)), min_size=1, max_size=6))
def test_fuzzed_packages_raise_only_package_error(tmp_path_factory, flips):
    base = bytearray(zip_of([("a.txt", b"hello " * 20), ("m/b.bin", bytes(range(200)))]))
    for pos, value in flips:
        base[pos % len(base)] = value
    work = tmp_path_factory.mktemp("fuzz")
    dest = work / "out"
    try:
        names = unpack_scene(bytes(base), dest)
    except PackageError:
        assert list(work.iterdir()) == []
        return
    for name in names:  # whatever was accepted lies inside dest
        assert (dest / name).resolve().is_relative_to(dest.resolve())
