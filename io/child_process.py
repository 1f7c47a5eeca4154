"""A long stage in a child process that speaks JSON lines: the editor's training and labelling.

Why: the editor's window and its worker threads share one GIL. Work that holds the GIL for long
stretches (Open3D's TSDF, RANSAC and DBSCAN calls hold it for the whole call: 0.5 s for a
200 K-point DBSCAN and 2.1 s for a plane fit, measured here) or that runs much Python (a training
loop) stalls the main loop however the threads are scheduled. In a child process it only
competes for the CPU, and a crash there leaves the window alive.

Parent side: ``ChildProcess.start(module, args, log_path)`` runs ``python -m module args``; the
child's stdout carries the protocol (one JSON object per line, ``lines()``), its stderr goes to
``log_path``; ``send(command)`` writes one line to its stdin; ``wait()`` reaps it.
Child side: ``protocol_stream()`` returns an ``Emitter`` on a duplicate of stdout and points
stdout at stderr, so a stray print (Python or C) can never corrupt the protocol;
``read_commands(stream, on_command)`` feeds stdin lines to ``on_command`` and calls
``on_command("eof")`` when the parent has gone.
Settings: a child's settings are a frozen dataclass deriving from ``JsonSettings``, sent as one
JSON object on its command line (``to_json`` / ``from_json``), so their defaults live in one place.

Thread affinity: a ChildProcess is driven from one parent thread (a job's worker); ``send`` may be
called from any thread.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path


class ChildProcess:
    """The parent's handle on one child process (module docstring)."""

    def __init__(self, proc: subprocess.Popen, log_path: Path, cleanup: Sequence[Path] = ()) -> None:
        self.proc = proc
        self.log_path = Path(log_path)
        self._cleanup = list(cleanup)
        self._lock = threading.Lock()

    @classmethod
    def start(cls, module: str, args: Sequence[str], log_path: Path, cleanup: Sequence[Path] = ()):
        """Start ``python -m module *args``; stderr appended to ``log_path``; ``cleanup``: files
        to delete once it has exited."""
        log_path = Path(log_path)
        log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(log_path, "ab") as log:
            proc = subprocess.Popen([sys.executable, "-m", module, *map(str, args)], stdin=subprocess.PIPE,
                                    stdout=subprocess.PIPE, stderr=log, text=True, bufsize=1,
                                    env=dict(os.environ, PYTHONUNBUFFERED="1"))
        return cls(proc, log_path, cleanup)

    def send(self, command: str) -> bool:
        """Write one command line; False when the process is gone."""
        with self._lock:
            try:
                self.proc.stdin.write(command + "\n")
                self.proc.stdin.flush()
                return True
            except (BrokenPipeError, OSError, ValueError):
                return False

    def lines(self) -> Iterator[str]:
        """Non-empty protocol lines until the child closes its output (reads release the GIL)."""
        for line in self.proc.stdout:
            if line.strip():
                yield line

    def wait(self, timeout_s: float = 30.0) -> int:
        """Wait for the exit (kill after ``timeout_s``); its exit code."""
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()
        finally:
            for stream in (self.proc.stdin, self.proc.stdout):
                try:
                    stream.close()
                except (OSError, ValueError):  # BrokenPipe flushing a dead process's stdin
                    pass
            for path in self._cleanup:
                Path(path).unlink(missing_ok=True)

    def log_tail(self, n_chars: int = 4000) -> str:
        try:
            return self.log_path.read_text(encoding="utf-8", errors="replace")[-n_chars:]
        except OSError:
            return ""


class Emitter:
    """Writes ``{"event": name, **fields}`` lines to the protocol stream (child side)."""

    def __init__(self, stream) -> None:
        self.stream = stream
        self._lock = threading.Lock()

    def __call__(self, event: str, **fields) -> None:
        line = json.dumps({"event": event, **fields}, allow_nan=False) + "\n"
        with self._lock:
            self.stream.write(line)
            self.stream.flush()


def protocol_stream() -> Emitter:
    """The child's Emitter on a duplicate of fd 1; fd 1 and sys.stdout then go to stderr."""
    emit = Emitter(os.fdopen(os.dup(1), "w", encoding="utf-8"))
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    return emit


def read_commands(stream, on_command: Callable[[str], None]) -> None:
    """Child side: each stripped stdin line to ``on_command``, then ``on_command("eof")``."""
    for line in stream:
        if line.strip():
            on_command(line.strip())
    on_command("eof")


def start_command_reader(on_command: Callable[[str], None]) -> threading.Thread:
    """``read_commands(sys.stdin, on_command)`` on a daemon thread."""
    thread = threading.Thread(target=read_commands, args=(sys.stdin, on_command), daemon=True,
                              name="commands")
    thread.start()
    return thread


def error_fields(exc: BaseException) -> dict:
    """The ``error`` event's fields for an exception: a UserError keeps its what/fix."""
    import traceback

    from cloudstudio.io.errors import UserError
    if isinstance(exc, UserError):
        return {"user": True, "what": exc.what, "fix": exc.fix, "detail": ""}
    return {"user": False, "what": f"{type(exc).__name__}: {exc}", "fix": "", "detail": traceback.format_exc()}


class JsonSettings:
    """Base of a child process's settings (a frozen dataclass of int, float and str fields,
    optionally ``| None``): ``to_json`` for the parent, ``from_json`` for the child (ValueError
    for anything but a JSON object of known fields with values of the declared types). A
    subclass's ``__post_init__`` calls ``check_types()`` and adds its own range checks."""

    _TYPES = {"int": (int,), "float": (int, float), "str": (str,)}

    def check_types(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            kind, _, rest = str(f.type).partition(" | ")
            if rest == "None" and value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, self._TYPES[kind]):
                raise ValueError(f"{type(self).__name__}.{f.name} must be {f.type}, got {value!r}")

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self))

    @classmethod
    def from_json(cls, text: str):
        doc = json.loads(text)
        if not isinstance(doc, dict) or not set(doc) <= {f.name for f in dataclasses.fields(cls)}:
            raise ValueError(f"not {cls.__name__}: {text[:80]!r}")
        return cls(**doc)
