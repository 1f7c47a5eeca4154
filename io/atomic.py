"""Atomic writes: a crash, a kill or a full disk never leaves a half-written file or folder.

Files are written to a temporary sibling, flushed to disk and renamed over the target
(`os.replace` is atomic on one filesystem). Folders are built under a temporary sibling name and
renamed into place when complete (:func:`atomic_dir`). Thread affinity: any thread; two writers
racing on the same target end with one complete version, never a mix.

Leftovers of a killed writer (``.NAME.PID.*.tmp`` files, ``.NAME.partial-PID-*`` folders,
``.NAME.old-PID`` folders: every temporary name carries its writer's PID) are cleaned by the next
write of the same target (:func:`clean_stale`) once that PID is gone; an ``old`` folder whose
target is missing (killed between the two renames) is put back instead of deleted.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any, Iterator


def _read_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# Read once at import: os.umask can only be read by setting it, which is not thread-safe.
_UMASK = _read_umask()


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True  # someone else's live process (or not a PID we can judge): leave it
    return True


def clean_stale(target: Path | str) -> list[Path]:
    """Remove (or, for an orphaned ``old`` folder, restore) the temporary siblings of `target`
    that a killed writer left (module docstring); -> what was removed or restored."""
    target = Path(target)
    pattern = re.compile(rf"\.{re.escape(target.name)}\.(?:(\d+)\..*\.tmp|partial-(\d+)-.*|old-(\d+))")
    done = []
    try:
        names = [p for p in target.parent.iterdir() if p.name.startswith(f".{target.name}.")]
    except OSError:
        return done
    for p in names:
        m = pattern.fullmatch(p.name)
        if m is None:
            continue
        pid = int(next(g for g in m.groups() if g is not None))
        if pid == os.getpid() or _pid_alive(pid):
            continue
        with contextlib.suppress(OSError):
            if m.group(3) is not None and not os.path.lexists(target):
                os.replace(p, target)  # killed between moving the old one aside and the new one in
            elif p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
            done.append(p)
    return done


def atomic_write_bytes(path: Path | str, data: bytes) -> None:
    """Write `data` to `path` atomically (temp file in the same folder + fsync + rename).

    The file gets the usual permissions (0666 minus the umask), not mkstemp's private 0600.
    """
    path = Path(path)
    clean_stale(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_text(path: Path | str, text: str) -> None:
    """Write UTF-8 `text` to `path` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: Path | str, obj: Any) -> None:
    """Write `obj` as indented JSON atomically; refuses NaN/inf (not valid JSON)."""
    atomic_write_text(path, json.dumps(obj, indent=2, allow_nan=False, sort_keys=False) + "\n")


@contextlib.contextmanager
def atomic_dir(target: Path | str, replace: bool = False) -> Iterator[Path]:
    """Build a folder under a temporary sibling name; move it to `target` when the block succeeds.

    Missing parent folders of `target` are created. Yields the temporary folder to fill. On an exception it is deleted and `target` is untouched.
    If `target` exists it is replaced only when `replace` is true (the old one is moved aside first
    and deleted only after the new one is in place); otherwise FileExistsError is raised before any
    work starts.
    """
    target = Path(target)
    clean_stale(target)
    if target.exists() and not replace:
        raise FileExistsError(str(target))
    target.parent.mkdir(parents=True, exist_ok=True)  # `ingest video -o new/folder/room` makes new/folder
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.partial-{os.getpid()}-", dir=target.parent))
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    if target.exists():
        old = target.with_name(f".{target.name}.old-{os.getpid()}")
        os.replace(target, old)
    os.replace(tmp, target)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
