"""The project folder (DESIGN.md section 3): one capture, everything derived from it.

Layout::

    PROJECT/
      project.json          schema-versioned document: source, settings, stage records, edits
      frames/               keyframes at the working resolution (00000.jpg ...)
      sfm/                  database.db, sparse/0 (COLMAP model), scene.json (our cameras)
      model/                checkpoints (state dicts + JSON config; never pickled code)
      labels/  exports/
      logs/cloudstudio.log  rotating log: every stage, its timing and every error

Rules: every write is atomic (io.atomic); `project.json` is validated on open and a newer schema
or a damaged file is refused with a ProjectError, never half-read. Thread affinity: a Project is
owned by one thread at a time (the CLI's main thread or the editor's job worker); `save()` may be
called from that thread only.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import logging
import logging.handlers
import os
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

from cloudstudio import __version__
from cloudstudio.io.atomic import atomic_write_json
from cloudstudio.io.errors import InputError, ProjectError

SCHEMA_VERSION = 1
PROJECT_FILE = "project.json"
SUBDIRS = ("frames", "sfm", "model", "labels", "exports", "logs")


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


@dataclass
class Project:
    """An open project folder. Create with :meth:`create` or :meth:`open`, never directly."""

    root: Path
    doc: dict[str, Any] = field(default_factory=dict)

    # ---- locations -------------------------------------------------------------------------
    @property
    def frames_dir(self) -> Path:
        return self.root / "frames"

    @property
    def sfm_dir(self) -> Path:
        return self.root / "sfm"

    @property
    def model_dir(self) -> Path:
        return self.root / "model"

    @property
    def labels_dir(self) -> Path:
        return self.root / "labels"

    @property
    def exports_dir(self) -> Path:
        return self.root / "exports"

    @property
    def log_path(self) -> Path:
        return self.root / "logs" / "cloudstudio.log"

    # ---- life cycle ------------------------------------------------------------------------
    @classmethod
    def create(cls, root: Path | str, source: dict[str, Any] | None = None,
               settings: dict[str, Any] | None = None) -> "Project":
        """Make a new project in `root`, which must not exist or be an empty folder."""
        root = Path(root)
        if root.exists() and (not root.is_dir() or any(root.iterdir())):
            raise ProjectError(f"'{root}' already exists and is not empty.",
                               "Choose another output folder, or pass --overwrite to replace it.")
        try:
            for sub in SUBDIRS:
                (root / sub).mkdir(parents=True, exist_ok=True)
        except PermissionError as exc:
            raise ProjectError(f"Cannot create the project folder '{root}': permission denied.",
                               "Choose an output folder you can write to.") from exc
        doc = {"schema_version": SCHEMA_VERSION, "app_version": __version__, "created": _now(),
               "modified": _now(), "source": dict(source or {}), "settings": dict(settings or {}),
               "stages": {}, "edits": []}
        project = cls(root=root, doc=doc)
        project.save()
        return project

    @classmethod
    def open(cls, root: Path | str) -> "Project":
        """Open an existing project, validating project.json completely before returning."""
        root = Path(root)
        path = root / PROJECT_FILE
        if not path.is_file():
            raise ProjectError(f"'{root}' is not a cloudstudio project (no {PROJECT_FILE}).",
                               "Open the folder that `cloudstudio ingest` created, or ingest a video first.")
        from cloudstudio.io.file_schemas import PROJECT_FIX, read_json
        doc = read_json(path, "project file", PROJECT_FIX)
        validate_document(doc, path)
        for sub in SUBDIRS:
            (root / sub).mkdir(exist_ok=True)
        return cls(root=root, doc=doc)

    def save(self) -> None:
        """Write project.json atomically."""
        self.doc["modified"] = _now()
        try:
            atomic_write_json(self.root / PROJECT_FILE, self.doc)
        except PermissionError as exc:
            raise ProjectError(f"Cannot save '{self.root / PROJECT_FILE}': permission denied.",
                               "Make the project folder writable, or copy it somewhere you can write.") from exc

    # ---- logging and stages ----------------------------------------------------------------
    def logger(self) -> logging.Logger:
        """This project's logger, writing to logs/cloudstudio.log (5 MB, 3 backups)."""
        log = logging.getLogger(f"cloudstudio.project.{self.root.resolve()}")
        target = str(self.log_path.resolve())
        if not any(getattr(h, "baseFilename", None) == target for h in log.handlers):
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
            handler = logging.handlers.RotatingFileHandler(target, maxBytes=5_000_000, backupCount=3,
                                                           encoding="utf-8")
            handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
            log.addHandler(handler)
            log.setLevel(logging.DEBUG)
            log.propagate = False
        return log

    def close_log(self) -> None:
        """Close the log file handles (tests and the editor call this before deleting folders)."""
        log = logging.getLogger(f"cloudstudio.project.{self.root.resolve()}")
        for h in list(log.handlers):
            h.close()
            log.removeHandler(h)

    @contextlib.contextmanager
    def stage(self, name: str) -> Iterator[dict[str, Any]]:
        """Run one pipeline stage: log its start, timing and any error; record it in project.json.

        Yields a dict the stage fills with its own figures (saved under stages[name]). A failed
        run's record keeps the last successful one under "last_ok".
        """
        log = self.logger()
        record: dict[str, Any] = {}
        log.info("stage %s: start", name)
        t0 = time.perf_counter()
        try:
            yield record
        except BaseException as exc:
            seconds = time.perf_counter() - t0
            log.error("stage %s: failed after %.2f s: %s\n%s", name, seconds, exc, traceback.format_exc())
            previous = self.doc["stages"].get(name)
            failed = {**record, "ok": False, "seconds": round(seconds, 3), "error": str(exc), "finished": _now()}
            if isinstance(previous, dict):  # a failed or aborted run never erases the last good run's record
                good = previous if previous.get("ok") else previous.get("last_ok")
                if isinstance(good, dict):
                    failed["last_ok"] = {k: v for k, v in good.items() if k != "last_ok"}
            self.doc["stages"][name] = failed
            with contextlib.suppress(ProjectError, OSError):
                self.save()
            raise
        seconds = time.perf_counter() - t0
        self.doc["stages"][name] = {**record, "ok": True, "seconds": round(seconds, 3), "finished": _now()}
        log.info("stage %s: done in %.2f s %s", name, seconds, json.dumps(record, default=str)[:2000])
        self.save()


def validate_document(doc: Any, path: Path | str = PROJECT_FILE) -> None:
    """Raise ProjectError unless `doc` is a complete project document this version can read
    (the declared schema io.file_schemas.ProjectDocument; a newer schema_version is refused)."""
    from cloudstudio.io.file_schemas import check_project_document
    check_project_document(doc, path, SCHEMA_VERSION, __version__)


def check_writable_parent(target: Path) -> None:
    """Fail early (before any work) if a project cannot be created at `target`.

    Probes by creating and deleting a file, because permission bits alone say nothing for root
    or for read-only mounts.
    """
    parent = Path(os.path.abspath(target)).parent
    while not parent.exists():
        parent = parent.parent
    probe = parent / f".cloudstudio-write-probe-{os.getpid()}"
    try:
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise ProjectError(f"Cannot write to '{parent}' ({exc.strerror or exc}).",
                           "Choose an output folder you can write to (e.g. in your home folder).") from exc


class OverwriteRefused(ProjectError, InputError):
    """The output folder exists and may not be replaced (it is not a cloudstudio project, or it
    is, contains or lies inside the input). Both a ProjectError and an InputError."""


def is_project(folder: Path | str) -> bool:
    """True when `folder` holds a project.json this code wrote (parsed and validated)."""
    path = Path(folder) / PROJECT_FILE
    try:
        if not path.is_file() or path.stat().st_size > 64 * 1024 * 1024:
            return False
        validate_document(json.loads(path.read_text(encoding="utf-8")), path)
    except (OSError, ValueError, UnicodeDecodeError, RecursionError, ProjectError):
        return False
    return True


def check_output_folder(out: Path | str, sources: Iterable[Path | str], overwrite: bool) -> bool:
    """Decide whether a new project may be written at `out` (ingest and import both ask here).

    -> True when `out` exists (an empty folder, or a project --overwrite may replace), False when
    it does not. Raises OverwriteRefused, before anything is written, when `out` is a file, is a
    non-empty folder without `overwrite`, and with `overwrite` when it is the input, contains or
    lies inside one of `sources` (symlinks followed), or is not a cloudstudio project (no valid
    project.json): --overwrite replaces a project, never a folder of the user's files.
    """
    out = Path(out)
    if not os.path.lexists(out):
        return False
    if not out.is_dir():
        raise OverwriteRefused(f"'{out}' exists and is not a folder; it was left untouched.",
                               "Choose a new folder for the project.")
    try:
        empty = not any(out.iterdir())
    except OSError as exc:
        raise OverwriteRefused(f"'{out}' cannot be read ({exc.strerror or exc}); it was left "
                               "untouched.", "Choose a new folder for the project.") from None
    if empty:
        return True
    if not overwrite:
        raise OverwriteRefused(f"'{out}' already exists and is not empty; it was left untouched.",
                               "Choose another output folder, or pass --overwrite to replace it.")
    real = Path(os.path.realpath(out))
    inputs = [(src, Path(os.path.realpath(os.path.expanduser(str(src))))) for src in sources]
    clash = ([("is the input itself", s) for s, r in inputs if r == real]
             + [(f"contains the input '{s}'", s) for s, r in inputs if real in r.parents]
             + [(f"lies inside the input '{s}'", s) for s, r in inputs if r in real.parents])
    if clash:
        raise OverwriteRefused(f"'{out}' {clash[0][0]}; --overwrite would delete the input, so "
                               "nothing was changed.", "Choose an output folder outside the input "
                               "(for example next to it).")
    if not is_project(out):
        raise OverwriteRefused(f"'{out}' is not a cloudstudio project (it has no valid "
                               f"{PROJECT_FILE}), so --overwrite will not delete it; it was left "
                               "untouched.", "Choose a new or empty output folder, or delete "
                               f"'{out}' yourself if you no longer need what it holds.")
    return True


PROJECT_OWN = (PROJECT_FILE, "frames", "sfm", "model", "labels", "logs")  # what no export may replace


def check_output_file(out: Path | str, force: bool = False, project: Path | str | None = None) -> Path:
    """Decide whether a command may write the file `out` (cameras, render, export -o) -> out.

    Raises OverwriteRefused, before anything is written, when `out` exists and `force` is not
    given, when it exists and is not a regular file (a folder, a device), and always (even with
    `force`) when it is one of `project`'s own files: its project.json or anything under
    frames/, sfm/, model/, labels/ or logs/ (symlinks followed). The parent folder is created
    elsewhere (the writer's atomic write); a missing parent is fine here."""
    out = Path(out)
    real = Path(os.path.realpath(os.path.expanduser(str(out))))
    if project is not None:
        root = Path(os.path.realpath(project))
        for name in PROJECT_OWN:
            own = root / name
            if real == own or own in real.parents:
                raise OverwriteRefused(f"'{out}' is the project's own {name}; writing there would damage the "
                                       "project, so nothing was written.",
                                       f"Choose a file outside {root / name} (for example in {root / 'exports'}).")
    if not os.path.lexists(out):
        return out
    if not out.is_file():
        raise OverwriteRefused(f"'{out}' exists and is not a file; it was left untouched.", "Choose another output file.")
    if not force:
        raise OverwriteRefused(f"'{out}' already exists; it was left untouched.",
                               "Choose another output file, or pass --force to replace it.")
    return out


LOCK_NAME = ".cloudstudio.lock"
_HELD: dict[str, list] = {}  # realpath -> [open lock file, depth]: re-entrant within a process


class ProjectBusy(ProjectError):
    """Another process holds the project's lock (it is training the same project)."""


@contextlib.contextmanager
def project_lock(project: Path | str, what: str):
    """Hold PROJECT's exclusive lock while `what` (e.g. "train") runs: two trainings of one
    project would each save over the other's steps. An advisory ``fcntl.flock`` on
    PROJECT/.cloudstudio.lock, so the OS releases it when the holder dies (kill -9 included);
    the file names the holder (pid, what, command, host, since) for the ProjectBusy message.
    Re-entrant within one process. Where flock does not exist (Windows) no lock is taken.
    Thread affinity: any thread; the lock belongs to the process."""
    root = Path(project)
    key = os.path.realpath(root)
    if key in _HELD:
        _HELD[key][1] += 1
        try:
            yield
        finally:
            _HELD[key][1] -= 1
        return
    try:
        import fcntl
    except ImportError:  # no advisory locks on this platform
        yield
        return
    path = root / LOCK_NAME
    f = open(path, "a+", encoding="utf-8")
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.seek(0)
        holder = f.read().strip() or "another cloudstudio process"
        f.close()
        raise ProjectBusy(f"The project '{root}' is busy: {holder}.",
                          "Wait for it to finish (or stop it), then try again.") from None
    import socket
    import sys
    f.seek(0)
    f.truncate()
    f.write(f"{what} by process {os.getpid()} ({' '.join(sys.argv[:3])[:120]}) on {socket.gethostname()} "
            f"since {time.strftime('%Y-%m-%d %H:%M:%S')}")
    f.flush()
    _HELD[key] = [f, 1]
    try:
        yield
    finally:
        _HELD[key][1] -= 1
        if _HELD[key][1] == 0:
            del _HELD[key]
            with contextlib.suppress(OSError):
                f.truncate(0)
            f.close()  # closing releases the flock
