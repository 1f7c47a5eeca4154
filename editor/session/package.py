"""Scene packages for a session: pack a whitelist of project files, unpack received ones safely.

Format: a ZIP (deflate, level 6) whose entries are regular files named by POSIX paths relative
to the project folder, in sorted order, each stamped 1980-01-01 00:00:00 with mode 0644 and
Unix as the creating system, so the same files give the same bytes and the same SHA-256 (the
cache key) on the same zlib. No directory entries, no links, nothing but file contents.

`pack_scene` reads only regular files under the folder that the whitelist's patterns select
(and, for a request naming files, only those among them): a name with '..', an absolute path,
a symlink or a file resolving outside the folder is refused with PackageError. The session
protocol itself never carries a file name from a follower (it offers one package by hash and
sends it by chunk index), so this is the second line of defence, not the first.

`unpack_scene` treats the package as hostile. Before writing anything it checks the archive
against the caps (entry count, total declared size, per-entry compression ratio) and every name
(no absolute or drive paths, no '..' or '.' or empty components, no backslashes or control
characters, no duplicates, also after case folding and NFC normalisation, no file that is also
a folder); it refuses any entry that is not a regular file (symlinks, devices, FIFOs: ZIP has
no hard links). While extracting it counts the bytes actually produced against the declared
sizes and the caps (a forged header cannot smuggle more), and zipfile's CRC check catches a
forged smaller size. Everything is written into a fresh temporary sibling folder that is renamed
to `dest_dir` only when all of it succeeded (io.atomic.atomic_dir): a failure leaves nothing.

Why zipfile by hand rather than `extractall`: extractall sanitises names silently instead of
refusing, and has no size, ratio or count limits.
"""

from __future__ import annotations

import hashlib
import io
import stat
import struct
import unicodedata
import zipfile
import zlib
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Iterable

from ...io.atomic import atomic_dir
from ...io.errors import InputError

ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)
RATIO_FLOOR_BYTES = 1 << 20  # entries smaller than this may compress arbitrarily well (JSON)
_READ = 1 << 16
_FORBIDDEN = set('\\:*?"<>|')

# The project files a viewer needs to look at a scene (DESIGN.md section 3); never frames/,
# logs/ or anything the whitelist does not name.
SCENE_WHITELIST: tuple[str, ...] = (
    "project.json", "sfm/scene.json", "sfm/points.ply", "model/*.json", "model/checkpoint.pt", "model/proxy.npz",
    "labels/*.json", "labels/*.npz", "exports/proxy.ply")


class PackageError(InputError):
    """A scene package (or a request for one) that is unsafe, damaged or over the limits."""


def _clean_name(name: str) -> str:
    """`name` if it is a safe relative POSIX path, else PackageError."""
    if not isinstance(name, str) or not name:
        raise PackageError(f"Package entry name {name!r} is empty.", "Share the scene again.")
    bad = (name.startswith("/") or PureWindowsPath(name).drive or PureWindowsPath(name).root
           or any(c in _FORBIDDEN or unicodedata.category(c) == "Cc" for c in name))
    parts = name.split("/")
    if bad or any(p in ("", ".", "..") for p in parts) or len(name.encode("utf-8")) > 1024:
        raise PackageError(f"Package entry {name!r} is not a plain relative path.",
                           "Refuse this package: it tries to write outside its folder.")
    return name


def _whitelisted(folder: Path, allow: Iterable[str]) -> dict[str, Path]:
    root = folder.resolve()
    files: dict[str, Path] = {}
    for pattern in allow:
        _clean_name(pattern.replace("*", "x").replace("?", "x"))  # same rules as names
        for path in folder.glob(pattern):
            rel = path.relative_to(folder).as_posix()
            if path.is_symlink():
                raise PackageError(f"{path} is a symbolic link; scenes share only real files.",
                                   "Replace the link by the file it points to.")
            if not path.resolve().is_relative_to(root):
                raise PackageError(f"{path} lies outside the project folder {folder}.",
                                   "Keep scene files inside the project folder.")
            if path.is_file():
                files[rel] = path
    return files


def pack_scene(folder: Path | str, allow: Iterable[str] = SCENE_WHITELIST,
               only: Iterable[str] | None = None) -> bytes:
    """ZIP of the whitelisted regular files under `folder` (deterministic bytes).

    allow: glob patterns relative to `folder` ('model/*.pt'); only: if given, the relative
    names wanted (e.g. from a request), each of which must be one of the whitelisted files.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise PackageError(f"Project folder {folder} does not exist.", "Open a saved project.")
    files = _whitelisted(folder, allow)
    if only is not None:
        wanted = {_clean_name(n) for n in only}
        refused = sorted(wanted - files.keys())
        if refused:
            raise PackageError(f"Refusing to share {refused[0]!r}: not a whitelisted scene file.",
                               "Only the scene's own files can be shared.")
        files = {k: v for k, v in files.items() if k in wanted}
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for rel in sorted(files):
            info = zipfile.ZipInfo(rel, date_time=ZIP_EPOCH)
            info.compress_type, info.create_system = zipfile.ZIP_DEFLATED, 3
            info.external_attr = (stat.S_IFREG | 0o644) << 16
            with open(files[rel], "rb") as src, zf.open(info, "w") as dst:
                while block := src.read(_READ):
                    dst.write(block)
    return buf.getvalue()


def _check_entries(infos: list[zipfile.ZipInfo], max_total_bytes: int, max_files: int,
                   max_ratio: float) -> None:
    if len(infos) > max_files:
        raise PackageError(f"Package has {len(infos)} entries, over the limit of {max_files}.",
                           "Refuse this package.")
    total = sum(i.file_size for i in infos)
    if total > max_total_bytes:
        raise PackageError(f"Package would unpack to {total} bytes, over {max_total_bytes}.",
                           "Refuse this package or raise the viewer's size limit.")
    seen: set[str] = set()
    folders: set[str] = set()
    for info in infos:
        name = _clean_name(info.filename)
        mode = info.external_attr >> 16
        kind = stat.S_IFMT(mode) if info.create_system == 3 else 0  # 0: type not recorded
        if info.is_dir() or kind not in (0, stat.S_IFREG):
            raise PackageError(f"Package entry {name!r} is not a regular file (mode {mode:o}).",
                               "Refuse this package: links and devices are never shared.")
        if info.flag_bits & 0x1:
            raise PackageError(f"Package entry {name!r} is encrypted.", "Refuse this package.")
        key = unicodedata.normalize("NFC", name).casefold()
        if key in seen:
            raise PackageError(f"Package has two entries named {name!r}.", "Refuse this package.")
        seen.add(key)
        folders.update("/".join(key.split("/")[:k]) for k in range(1, key.count("/") + 1))
        if info.file_size > RATIO_FLOOR_BYTES and \
                info.file_size > max_ratio * max(info.compress_size, 1):
            raise PackageError(f"Package entry {name!r} expands {info.file_size} bytes from "
                               f"{info.compress_size}: over the ratio {max_ratio:g}.",
                               "Refuse this package: it looks like a zip bomb.")
    if seen & folders:
        raise PackageError(f"Package entry {sorted(seen & folders)[0]!r} is both a file and a "
                           "folder.", "Refuse this package.")


def _extract(zf: zipfile.ZipFile, info: zipfile.ZipInfo, target: Path, budget: int) -> int:
    """Write one entry; return its size. Stops at the declared size or the remaining budget."""
    target.parent.mkdir(parents=True, exist_ok=True)
    written = 0
    with zf.open(info) as src, open(target, "xb") as dst:
        while block := src.read(_READ):
            written += len(block)
            if written > info.file_size or written > budget:
                raise PackageError(f"Package entry {info.filename!r} is larger than declared.",
                                   "Refuse this package.")
            dst.write(block)
    if written != info.file_size:
        raise PackageError(f"Package entry {info.filename!r} is shorter than declared.",
                           "Refuse this package.")
    return written


def unpack_scene(data: bytes, dest_dir: Path | str, *, max_total_bytes: int = 1 << 30,
                 max_files: int = 10_000, max_ratio: float = 100.0,
                 expected_sha256: bytes | str | None = None) -> list[str]:
    """Unpack a scene package into the new folder `dest_dir`; return the names written.

    dest_dir must not exist (its parent must). expected_sha256 (32 bytes or hex), if given, is
    checked first. Raises PackageError for anything unsafe or damaged, leaving no trace.
    """
    dest = Path(dest_dir)
    if expected_sha256 is not None:
        want = bytes.fromhex(expected_sha256) if isinstance(expected_sha256, str) \
            else expected_sha256
        if hashlib.sha256(data).digest() != want:
            raise PackageError("The scene package does not match its hash.",
                               "It was damaged in transfer; ask the host to share again.")
    if dest.exists():
        raise PackageError(f"{dest} exists already.", "Unpack into a new folder.")
    if not dest.parent.is_dir():
        raise PackageError(f"Folder {dest.parent} does not exist.", "Create it first.")
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            infos = zf.infolist()
            _check_entries(infos, max_total_bytes, max_files, max_ratio)
            with atomic_dir(dest) as tmp:
                budget = max_total_bytes
                for info in infos:
                    target = tmp.joinpath(*PurePosixPath(info.filename).parts)
                    budget -= _extract(zf, info, target, budget)
    except PackageError:
        raise
    except (zipfile.BadZipFile, zipfile.LargeZipFile, zlib.error, struct.error, EOFError,
            ValueError, NotImplementedError, RuntimeError) as exc:  # what hostile bytes raise
        raise PackageError(f"The scene package is damaged: {exc}.",
                           "Ask the host to share the scene again.") from exc
    except OSError as exc:
        raise PackageError(f"Could not write the scene into {dest}: {exc}.",
                           "Check the free disk space and the folder's permissions.") from exc
    return [i.filename for i in infos]
