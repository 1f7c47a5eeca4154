"""Atomic writes: a crash, a kill or a full disk never leaves a half-written file or folder.

Files are written to a temporary sibling, flushed to disk and renamed over the target
(`os.replace` is atomic on one filesystem). Folders are built under a temporary sibling name and
renamed into place when complete (:func:`atomic_dir`). Thread affinity: any thread; two writers
racing on the same target end with one complete version, never a mix.
"""

from __future__ import annotations

import contextlib
import json
import os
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


def atomic_write_bytes(path: Path | str, data: bytes) -> None:
    """Write `data` to `path` atomically (temp file in the same folder + fsync + rename).

    The file gets the usual permissions (0666 minus the umask), not mkstemp's private 0600.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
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

    Yields the temporary folder to fill. On an exception it is deleted and `target` is untouched.
    If `target` exists it is replaced only when `replace` is true (the old one is moved aside first
    and deleted only after the new one is in place); otherwise FileExistsError is raised before any
    work starts.
    """
    target = Path(target)
    if target.exists() and not replace:
        raise FileExistsError(str(target))
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.partial-", dir=target.parent))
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
