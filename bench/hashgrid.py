"""`cloudstudio bench hashgrid`: the C++ hash grid against the torch path, same run, same input.

Grid: nerfacto's field grid (16 levels x 2 features, 2^19 table, resolutions 16..2048; the 5
coarsest levels are dense). Points: uniform in [0,1]^3 (the worst case for caches: real
samples along rays are more coherent). fwd = forward without autograd; fwdbwd = forward plus
backward to the table (the training case without pose refinement); fwdbwd_x adds the gradient to
the positions (pose refinement). Each figure is the median over --repeats runs after one
warm-up; torch and cpp runs are interleaved so that load from other processes hits both alike:
compare the ratios (speedup_*), not the absolute milliseconds, across machines.
JSON: a list with one record per point count, keys n_points, levels, torch_fwd_ms,
torch_fwdbwd_ms, cpp_fwd_ms, cpp_fwdbwd_ms, speedup_fwdbwd (+ speedup_fwd, *_fwdbwd_x_ms,
speedup_fwdbwd_x, threads, build_or_load_s).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path


def add_parser(bsub) -> None:
    """Register `bench hashgrid` on the bench sub-parsers (the CLI's owner wires it)."""
    b = bsub.add_parser("hashgrid", help="C++ hash grid against the torch path (ms, speedups)")
    _add_arguments(b)


def _add_arguments(b: argparse.ArgumentParser) -> None:
    b.add_argument("--points", type=int, nargs="+", default=[2**16, 2**18], help="point counts")
    b.add_argument("--repeats", type=int, default=5, help="timed runs per figure (median)")
    b.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    b.add_argument("--json", help="write the figures here (default bench/results/hashgrid.json)")


def _timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return 1e3 * (time.perf_counter() - start)


def _cases(enc, x, backend: str) -> dict[str, object]:
    import torch
    enc.backend = backend
    xg = x.clone().requires_grad_(True)

    def fwd():
        with torch.no_grad():
            enc(x)

    def fwdbwd():
        enc.table.grad = None
        enc(x).sum().backward()

    def fwdbwd_x():
        enc.table.grad = None
        xg.grad = None
        enc(xg).sum().backward()
    return {"fwd": fwd, "fwdbwd": fwdbwd, "fwdbwd_x": fwdbwd_x}


def measure(n_points: int, repeats: int) -> dict[str, object]:
    """One record: medians over ``repeats`` interleaved torch / cpp runs on the nerfacto grid."""
    import torch

    from cloudstudio.nerf import hashgrid_cpp
    from cloudstudio.nerf.encodings import HashGridEncoding
    torch.manual_seed(0)
    enc = HashGridEncoding(16, 2, 19, 16, 2048, backend="torch")
    x = torch.rand(n_points, 3)
    times: dict[str, list[float]] = {}
    for backend in ("torch", "cpp"):  # warm-up: allocator, page faults, first-touch of the table
        for name, fn in _cases(enc, x, backend).items():
            fn()
    for _ in range(repeats):
        for backend in ("torch", "cpp"):
            for name, fn in _cases(enc, x, backend).items():
                times.setdefault(f"{backend}_{name}_ms", []).append(_timed(fn))
    rec: dict[str, object] = {"n_points": n_points, "levels": enc.num_levels, "threads": torch.get_num_threads(),
                              "build_or_load_s": hashgrid_cpp.load_seconds()}
    rec.update({k: round(statistics.median(v), 3) for k, v in times.items()})
    for name in ("fwd", "fwdbwd", "fwdbwd_x"):
        rec[f"speedup_{name}"] = round(rec[f"torch_{name}_ms"] / rec[f"cpp_{name}_ms"], 2)
    return rec


def main(args) -> int:
    import torch

    from cloudstudio.nerf import hashgrid_cpp
    if args.threads:
        torch.set_num_threads(args.threads)
    if hashgrid_cpp.load_extension() is None:
        print(f"the C++ hash grid did not build: {hashgrid_cpp.load_error()}", file=sys.stderr)
        return 1
    recs = [measure(n, args.repeats) for n in args.points]
    print(f"{'points':>9}{'torch fwd':>11}{'cpp fwd':>9}{'torch f+b':>11}{'cpp f+b':>9}{'speedup':>9}"
          f"{'f+b+x speedup':>15}")
    for r in recs:
        print(f"{r['n_points']:>9}{r['torch_fwd_ms']:>11.1f}{r['cpp_fwd_ms']:>9.1f}{r['torch_fwdbwd_ms']:>11.1f}"
              f"{r['cpp_fwdbwd_ms']:>9.1f}{r['speedup_fwdbwd']:>9.2f}{r['speedup_fwdbwd_x']:>15.2f}")
    path = Path(args.json) if args.json else Path(__file__).resolve().parent / "results" / "hashgrid.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    from cloudstudio.bench.machine_record import with_machine
    recs = [with_machine(r) for r in recs]
    path.write_text(json.dumps(recs, indent=2) + "\n")
    print(f"wrote {path} (ms are medians of {args.repeats} runs, {recs[0]['threads']} threads)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m cloudstudio.bench.hashgrid", description=__doc__.splitlines()[0])
    _add_arguments(parser)
    raise SystemExit(main(parser.parse_args()))
