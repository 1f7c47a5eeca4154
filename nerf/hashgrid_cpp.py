"""Compiled CPU hash grid: JIT build/load of nerf/csrc/hashgrid.cpp and its autograd Function.

Why hand-written: tcnn (instant-ngp's kernels) is CUDA-only, and the pure-torch hash grid spends
most of its time materialising (n, L, 8) index/weight tensors and in index_add's backward. The
kernel computes the same numbers as ``HashGridEncoding``'s torch path (the reference; same
clamping, cell choice, uint32 hash, weight product order) without those intermediates:
forward and position gradient parallel over points, table gradient parallel over levels (each
level owns disjoint table rows: no atomics, deterministic). Supports float32 and float64 CPU
tensors; anything else stays on the torch path.

Build: ``torch.utils.cpp_extension.load`` (needs a C++ compiler and ninja), flags -O3 -fopenmp
(no -march=native: the build dir may be shared by a fleet of different CPUs). Cached in
$TORCH_EXTENSIONS_DIR, else $XDG_CACHE_HOME/cloudstudio/torch_extensions (~/.cache/...), in a
folder named by python/torch version and a hash of the source, so a cached build is only reused
for the same source. A first build takes ~30-60 s; later loads ~1 s.

API: ``load_extension() -> module | None`` (memoised; ``load_error()`` says why it is None),
``hash_grid_cpp(enc, x) -> (n, L*F)`` differentiable to x and ``enc.table`` (first order only).
"""

from __future__ import annotations

import functools
import hashlib
import logging
import os
import shutil
import sys
import threading
import time
from pathlib import Path

import torch

SOURCE = Path(__file__).resolve().parent / "csrc" / "hashgrid.cpp"
# one extension, two translation units: raykernels.cpp holds the fused sampler kernels (nerf/raykernels.py)
SOURCES = (SOURCE, SOURCE.parent / "raykernels.cpp")
_STATE: dict[str, object] = {"error": None, "build_seconds": None}
_LOCK = threading.Lock()  # a UI thread and a trainer worker may both ask first
_log = logging.getLogger(__name__)


def build_directory() -> Path:
    """Where the JIT build lives (created on demand); keyed by python, torch and source hash."""
    root = os.environ.get("TORCH_EXTENSIONS_DIR")
    if root:
        base = Path(root)
    else:
        base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "cloudstudio" / "torch_extensions"
    tag = f"py{sys.version_info.major}{sys.version_info.minor}_torch{torch.__version__.replace('+', '_')}"
    return base / tag / f"hashgrid_{source_hash()}"


@functools.lru_cache(maxsize=1)
def source_hash() -> str:
    """The first 10 hex digits of the SHA-256 of the C++ sources (names the build, keys plans)."""
    h = hashlib.sha256()
    for src in SOURCES:
        h.update(src.read_bytes())
    return h.hexdigest()[:10]




def missing_tools() -> str | None:
    """Why a JIT build cannot run here (no compiler / ninja / source), or None."""
    for src in SOURCES:
        if not src.is_file():
            return f"C++ source {src} is missing (package data not installed)"
    cxx = os.environ.get("CXX", "c++")
    if shutil.which(cxx) is None:
        return f"no C++ compiler ({cxx!r} not on PATH; install g++ or set CXX)"
    from torch.utils.cpp_extension import is_ninja_available
    venv_bin = Path(sys.executable).parent
    if shutil.which("ninja") is None and (venv_bin / "ninja").is_file():
        # `pip install ninja` puts it next to python: found even when the venv is not activated
        os.environ["PATH"] = f"{venv_bin}{os.pathsep}{os.environ.get('PATH', '')}"
    if not is_ninja_available():
        return "ninja is not installed (pip install ninja)"
    return None


def load_extension():
    """The compiled module, or None (see ``load_error()``); builds once, then loads the cache."""
    with _LOCK:
        return _load_once()


@functools.lru_cache(maxsize=1)
def _load_once():
    reason = missing_tools()
    if reason is not None:
        _STATE["error"] = reason
        return None
    from torch.utils.cpp_extension import load
    folder = build_directory()
    folder.mkdir(parents=True, exist_ok=True)
    name = f"cloudstudio_hashgrid_{source_hash()}"
    if not (folder / f"{name}.so").exists():
        _log.info("building the C++ hash grid in %s (first use on this machine, ~30-60 s)", folder)
    start = time.perf_counter()
    try:
        module = load(name=name, sources=[str(src) for src in SOURCES],
                      extra_cflags=["-O3", "-fopenmp"], extra_ldflags=["-fopenmp"],
                      build_directory=str(folder), verbose=False)
    except Exception as exc:  # compiler errors, missing headers, link errors: fall back
        _STATE["error"] = f"building {SOURCE.name} failed: {type(exc).__name__}: {str(exc)[-400:]}"
        return None
    _STATE["build_seconds"] = time.perf_counter() - start
    return module


def load_error() -> str | None:
    """Why ``load_extension()`` returned None (None if it loaded or was not tried)."""
    return _STATE["error"]  # type: ignore[return-value]


def load_seconds() -> float | None:
    """Seconds the successful ``load_extension()`` took (a build, or a cache load)."""
    return _STATE["build_seconds"]  # type: ignore[return-value]


def supports(x: torch.Tensor, table: torch.Tensor) -> bool:
    """Inputs the kernel handles: CPU float32/float64, positions and table of one dtype."""
    return (x.device.type == "cpu" and table.device.type == "cpu" and x.dtype == table.dtype
            and x.dtype in (torch.float32, torch.float64))


class _HashGridFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, table, meta):  # meta: (offsets, res, dense, table_size, sizes)
        ext = load_extension()
        ctx.save_for_backward(x, table)
        ctx.meta = meta
        return ext.forward(x, table, meta[0], meta[1], meta[2], meta[3])

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        x, table = ctx.saved_tensors
        need_x, need_table = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        offsets, res, dense, table_size, sizes = ctx.meta
        gx, gt = load_extension().backward(grad_out.contiguous(), x, table, offsets, res, dense,
                                           table_size, sizes, need_x, need_table)
        return gx, gt, None


def hash_grid_cpp(enc, x: torch.Tensor) -> torch.Tensor:
    """``enc``'s encoding of x (n, 3) by the compiled kernel; raises RuntimeError if unusable."""
    if load_extension() is None:
        raise RuntimeError(f"the C++ hash grid is unavailable: {load_error()}")
    if not supports(x, enc.table):
        raise RuntimeError(f"the C++ hash grid takes CPU float32/float64 positions and table of one "
                           f"dtype, got {x.dtype} on {x.device} and {enc.table.dtype} on {enc.table.device}")
    meta = (enc.level_offsets, enc.resolutions, enc.dense_levels, enc.table_size, enc.level_sizes)
    return _HashGridFunction.apply(x.contiguous(), enc.table.contiguous(), meta)
