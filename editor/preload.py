"""Warm the imports and lazy initialisations the editor's jobs will need, once, at start-up.

Why: a job's first use of torch's optimiser imports ``torch._dynamo`` (1.6 s measured here), and
the training job imports cv2, the trainer and the dataset code; imports and extension-module
initialisation hold the GIL in long stretches, so doing them at the moment the user presses
Train stalled the window's main loop by 190-300 ms (bench/editor.py, faulthandler traces). Done
on a low-priority thread right after the window opens, while the user is still looking at it.

Thread affinity: ``start_preload`` from any thread; the work runs on its own daemon thread and
touches no editor state. Failures are logged and otherwise ignored: a job that needs a module
that failed here imports it again and reports the error itself.
"""

from __future__ import annotations

import importlib
import logging
import threading

from cloudstudio.editor.jobs import lower_thread_priority

log = logging.getLogger(__name__)

MODULES = ("cv2", "cloudstudio.nerf.cli_commands", "cloudstudio.nerf.trainer", "cloudstudio.nerf.data",
           "cloudstudio.nerf.bake", "scipy.spatial")


def preload(modules: tuple[str, ...] = MODULES) -> list[str]:
    """Import ``modules`` and run one fused Adam step on a 4-element tensor (what pulls in
    torch._dynamo). Returns the names that failed. Runs on the calling thread."""
    failed = []
    for name in modules:
        try:
            importlib.import_module(name)
        except Exception as exc:  # noqa: BLE001 - see the module docstring
            log.warning("preload: importing %s failed: %s", name, exc)
            failed.append(name)
    try:
        import torch
        p = torch.nn.Parameter(torch.zeros(4))
        opt = torch.optim.Adam([p], fused=True)
        p.grad = torch.ones(4)
        opt.step()
    except Exception as exc:  # noqa: BLE001
        log.warning("preload: the optimiser warm-up failed: %s", exc)
        failed.append("torch.optim")
    return failed


def start_preload(nice: int = 10) -> threading.Thread:
    """``preload()`` on a daemon thread below the caller's priority; returns the thread."""
    def run() -> None:
        lower_thread_priority(nice)
        preload()
    thread = threading.Thread(target=run, name="preload", daemon=True)
    thread.start()
    return thread
