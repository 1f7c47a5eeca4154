"""Ctrl-C for the command line: every command stops within ``STOP_S`` seconds of a SIGINT.

The first Ctrl-C asks the command to stop: Python's own ``KeyboardInterrupt`` in the main thread,
or a command's own handler (``train`` finishes its step and saves). Either way a deadline starts: a command still running ``STOP_S`` seconds later is ended there with status 130,
as a kill would end it. That is safe because every write is atomic (io/atomic.py: a kill leaves
the old file or the new one, and the next write of the same target cleans the temporary
leftovers). A second Ctrl-C ends the command at once the same way.

Why a watcher thread: Python runs a signal handler only when the main thread is between two
bytecodes, so a main thread inside a long native call (a torch kernel on a large batch, a LAPACK
routine, a slow disk) would not even see the Ctrl-C. The C-level handler also writes the signal
number to a wakeup pipe (`signal.set_wakeup_fd`); `_Watcher` blocks on that pipe in its own
thread and keeps the time, so the deadline holds while the main thread is stuck, as long as the
native call releases the GIL (torch, numpy's linear algebra and file I/O do). A native call that
holds the GIL delays the exit until it returns.

Thread affinity: `install` works on the main thread and does nothing elsewhere (the CLI called
from a worker thread, as in some tests). It leaves the SIGINT handler alone (an ignored SIGINT
stays ignored; asyncio still sees Python's default handler and installs its own). The commands
that run until the user stops them and clean up themselves (`host`, `join`, `edit`) run without
it (cli.py).
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from typing import Iterator, NoReturn

STOP_S = 2.5  # + interpreter exit: within the 3 s the CLI promises (issue 21)
EXIT_STATUS = 130  # 128 + SIGINT, what shells expect of a command ended by Ctrl-C


def hard_stop(why: str = "") -> NoReturn:
    """End the process now with status 130 (flushes the standard streams first)."""
    with contextlib.suppress(Exception):
        sys.stdout.flush()
    with contextlib.suppress(Exception):
        sys.stderr.write(f"\n{why or 'Stopped.'} Every file the command had finished writing is "
                         "complete; anything unfinished was left out.\n")
        sys.stderr.flush()
    os._exit(EXIT_STATUS)


class _Watcher:
    """Reads SIGINTs from the wakeup pipe; ends the process STOP_S after the first one, at once
    on the second, unless `stop` (the command ended) comes first."""

    def __init__(self, seconds: float) -> None:
        self.seconds = seconds
        self.read_fd, self.write_fd = os.pipe()
        os.set_blocking(self.write_fd, False)  # set_wakeup_fd requires it
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._run, name="ctrl-c-watcher", daemon=True)
        self.thread.start()

    def _next_sigint(self, timeout: float | None) -> bool:
        import select
        while not self.done.is_set():
            ready, _, _ = select.select([self.read_fd], [], [], timeout)
            if not ready:
                return False  # timed out
            data = os.read(self.read_fd, 64)
            if not data:
                return False
            if signal.SIGINT in data:
                return True
        return False

    def _run(self) -> None:
        if not self._next_sigint(None) or self.done.is_set():
            return
        if self._next_sigint(self.seconds) and not self.done.is_set():
            hard_stop("Ctrl-C again: ended at once.")
        if not self.done.is_set():
            hard_stop(f"Ctrl-C: the command did not stop within {self.seconds:g} s, so it was ended.")

    def stop(self) -> None:
        self.done.set()
        with contextlib.suppress(OSError):
            os.write(self.write_fd, b"\0")  # wake the thread so that it sees `done`
        self.thread.join(1.0)
        for fd in (self.read_fd, self.write_fd):
            with contextlib.suppress(OSError):
                os.close(fd)


@contextlib.contextmanager
def install(seconds: float = STOP_S) -> Iterator[None]:
    """The Ctrl-C deadline (module doc) for the block; main thread only."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    watcher = _Watcher(seconds)
    previous_fd = signal.set_wakeup_fd(watcher.write_fd, warn_on_full_buffer=False)
    try:
        yield
    finally:
        signal.set_wakeup_fd(previous_fd)
        watcher.stop()
