"""C++ hash grid against the torch path and the slow reference: outputs, both gradients, edges.

The extension is built (or loaded from its cache) once per module; the tests skip, saying why,
when this machine has no compiler or ninja. A build failure with the tools present fails.
"""

from __future__ import annotations

import logging

import pytest
import torch

from cloudstudio.nerf import encodings, hashgrid_cpp
from cloudstudio.nerf.encodings import HashGridEncoding, hash_grid_reference

TOL = {torch.float64: dict(rtol=1e-12, atol=1e-12), torch.float32: dict(rtol=1e-6, atol=1e-6)}


@pytest.fixture(scope="module")
def ext():
    reason = hashgrid_cpp.missing_tools()
    if reason is not None:
        pytest.skip(f"C++ hash grid not buildable here: {reason}")
    module = hashgrid_cpp.load_extension()
    if module is None:
        pytest.fail(f"compiler present but the build failed: {hashgrid_cpp.load_error()}")
    return module


def _grid(dtype, **kw) -> HashGridEncoding:
    torch.manual_seed(0)
    return HashGridEncoding(init_scale=1.0, backend="torch", **kw).to(dtype)  # big init: errors show


def _points(n: int, dtype, enc: HashGridEncoding) -> torch.Tensor:
    g = torch.Generator().manual_seed(n + 7)
    x = torch.rand(n, 3, generator=g, dtype=torch.float64)
    special = [[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.0, 1.0, 0.5], [-0.25, 1.5, 0.3]]  # faces, outside
    n_l = enc.resolutions[-1]
    special += [[3 / n_l, 5 / n_l, 0.5], [1 - 1 / n_l, 0.5, 2 / enc.resolutions[0]]]  # cell borders
    k = min(n, len(special))
    x[:k] = torch.tensor(special[:k], dtype=torch.float64)
    return x.to(dtype)


def _both(enc, x, fn):
    """Output and (grad x, grad table) of fn(enc, x) against fixed upstream gradients."""
    xr = x.clone().requires_grad_(True)
    out = fn(enc, xr)
    up = torch.randn(out.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64).to(x.dtype)
    gx, gt = torch.autograd.grad((out * up).sum(), [xr, enc.table])
    return out, gx, gt


def _cpp(enc, x):
    return hashgrid_cpp.hash_grid_cpp(enc, x)


def _close(a, b, dtype, scale=1.0):
    tol = TOL[dtype]
    torch.testing.assert_close(a, b, rtol=tol["rtol"], atol=tol["atol"] * scale)


GRIDS = [dict(num_levels=2, features_per_level=2, log2_hashmap_size=8, base_res=2, max_res=4),   # all dense
         dict(num_levels=4, features_per_level=2, log2_hashmap_size=10, base_res=4, max_res=32),
         dict(num_levels=6, features_per_level=1, log2_hashmap_size=12, base_res=8, max_res=128),
         dict(num_levels=3, features_per_level=4, log2_hashmap_size=6, base_res=16, max_res=64),  # all hashed
         dict(num_levels=3, features_per_level=3, log2_hashmap_size=9, base_res=4, max_res=40),   # runtime F
         dict(num_levels=4, features_per_level=2, log2_hashmap_size=10, base_res=4, max_res=32,
              dense_coarse_levels=False)]  # coarse levels hashed too (nerfstudio's torch layout)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("grid", GRIDS)
@pytest.mark.parametrize("n", [1, 6, 300])
def test_cpp_matches_torch_path_outputs_and_gradients(ext, dtype, grid, n) -> None:
    enc = _grid(dtype, **grid)
    x = _points(n, dtype, enc)
    out_c, gx_c, gt_c = _both(enc, x, _cpp)
    out_t, gx_t, gt_t = _both(enc, x, lambda e, p: e.forward_torch(p))
    _close(out_c, out_t, dtype)
    _close(gt_c, gt_t, dtype)
    # d out / d x carries a factor N_l (up to max_res): absolute errors scale with it
    _close(gx_c, gx_t, dtype, scale=grid["max_res"])
    assert gx_t[0].abs().sum() > 0  # the x = 0 face still passes gradient (clamp is inclusive)


@pytest.mark.parametrize("grid", GRIDS[1:4])
def test_cpp_matches_slow_reference(ext, grid) -> None:
    enc = _grid(torch.float64, **grid)
    x = _points(64, torch.float64, enc)
    out_c, gx_c, gt_c = _both(enc, x, _cpp)
    out_r, gx_r, gt_r = _both(enc, x, hash_grid_reference)
    _close(out_c, out_r, torch.float64)
    _close(gx_c, gx_r, torch.float64, scale=grid["max_res"])
    _close(gt_c, gt_r, torch.float64)


def test_gradcheck_inside_cells(ext) -> None:
    # finite differences need points away from cell borders and the cube faces (kinks there)
    enc = _grid(torch.float64, num_levels=2, features_per_level=2, log2_hashmap_size=6, base_res=3, max_res=5)
    x = ((torch.tensor([[0.2, 0.45, 0.7], [0.55, 0.1, 0.85]], dtype=torch.float64) * 15).floor() + 0.5) / 15
    table = enc.table.detach().clone().requires_grad_(True)

    meta = (enc.level_offsets, enc.resolutions, enc.dense_levels, enc.table_size, enc.level_sizes)

    def f(xx, tt):
        return hashgrid_cpp._HashGridFunction.apply(xx, tt, meta)
    assert torch.autograd.gradcheck(f, (x.requires_grad_(True), table), eps=1e-6, atol=1e-7)


def test_empty_input_gives_empty_output_and_zero_table_gradient(ext) -> None:
    enc = _grid(torch.float32, **GRIDS[1])
    x = torch.zeros(0, 3, requires_grad=True)
    out = _cpp(enc, x)
    assert out.shape == (0, enc.out_dim)
    gx, gt = torch.autograd.grad(out.sum(), [x, enc.table])
    assert gx.shape == (0, 3) and gt.shape == enc.table.shape and not gt.any()


def test_table_gradient_is_the_same_for_any_thread_count_and_split(ext) -> None:
    # one level and 9000 points: with 2 threads each level is split over 2 point ranges into a
    # private buffer (parts = min(threads / L, n / 4096) = 2), the 1-thread run is not split
    enc = _grid(torch.float64, num_levels=1, features_per_level=2, log2_hashmap_size=10, base_res=64, max_res=64)
    x = torch.rand(9000, 3, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    before = torch.get_num_threads()
    try:
        results = []
        for threads in (1, 2):
            torch.set_num_threads(threads)
            results.append(_both(enc, x, _cpp))
    finally:
        torch.set_num_threads(before)
    for a, b in zip(*results):
        _close(a, b, torch.float64)
    _close(results[0][2], _both(enc, x, lambda e, p: e.forward_torch(p))[2], torch.float64)


def test_nan_positions_do_not_read_outside_the_table(ext) -> None:
    # NaN coordinates are read as 0 by the kernel (documented), so they encode like x = 0
    enc = _grid(torch.float32, **GRIDS[1])
    x = torch.tensor([[float("nan"), 0.5, 0.25], [0.0, 0.5, 0.25]])
    out = _cpp(enc, x)
    torch.testing.assert_close(out[0], out[1])


def test_auto_backend_uses_the_kernel_and_matches_torch(ext) -> None:
    enc = _grid(torch.float32, **GRIDS[1])
    enc.backend = "auto"
    x = _points(50, torch.float32, enc)
    out = enc(x.requires_grad_(True))
    assert type(out.grad_fn).__name__ == "_HashGridFunctionBackward"
    torch.testing.assert_close(out, enc.forward_torch(x), rtol=1e-6, atol=1e-6)
    # the nerfacto field grid (5 dense + 11 hashed levels) through the module
    big = HashGridEncoding(16, 2, 19, 16, 2048, backend="cpp")
    xb = torch.rand(500, 3, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(big(xb), big.forward_torch(xb), rtol=1e-6, atol=1e-7)


def test_auto_falls_back_to_torch_with_one_warning(monkeypatch, caplog) -> None:
    monkeypatch.setattr(hashgrid_cpp, "load_extension", lambda: None)
    monkeypatch.setattr(hashgrid_cpp, "load_error", lambda: "no C++ compiler (test)")
    monkeypatch.setattr(encodings, "_warned", [])
    enc = _grid(torch.float64, **GRIDS[1])
    enc.backend = "auto"
    x = _points(20, torch.float64, enc)
    with caplog.at_level(logging.WARNING, logger="cloudstudio.nerf.encodings"):
        out1, out2 = enc(x), enc(x)
    torch.testing.assert_close(out1, hash_grid_reference(enc, x), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(out1, out2)
    msgs = [r.getMessage() for r in caplog.records if "C++ hash grid unavailable" in r.getMessage()]
    assert len(msgs) == 1 and "no C++ compiler (test)" in msgs[0]
    enc.backend = "cpp"
    with pytest.raises(RuntimeError, match="unavailable: no C\\+\\+ compiler"):
        enc(x)


def test_unsupported_inputs_stay_on_torch_or_raise(ext) -> None:
    enc = _grid(torch.float32, **GRIDS[1])
    enc.backend = "auto"
    x = torch.rand(10, 3, dtype=torch.float64)  # dtype differs from the float32 table
    with pytest.raises(RuntimeError):  # the torch path itself refuses mixed dtypes (matmul)
        enc(x)
    enc.backend = "cpp"
    with pytest.raises(RuntimeError, match="float32/float64"):
        enc(x)
    with pytest.raises(ValueError, match="backend"):
        HashGridEncoding(2, 2, 8, 2, 4, backend="cuda")


@pytest.mark.parametrize("wants", ["x", "table"])
def test_gradient_to_one_input_only(ext, wants) -> None:
    # x only (a frozen grid: the point-parallel pass) or table only (no pose refinement)
    enc = _grid(torch.float64, **GRIDS[1])
    x = _points(200, torch.float64, enc)
    grads = []
    for fn in (_cpp, lambda e, p: e.forward_torch(p)):
        xr = x.clone().requires_grad_(wants == "x")
        enc.table.requires_grad_(wants == "table")
        out = fn(enc, xr)
        up = torch.linspace(-1, 1, out.numel(), dtype=torch.float64).view(out.shape)
        grads.append(torch.autograd.grad((out * up).sum(), xr if wants == "x" else enc.table)[0])
    enc.table.requires_grad_(True)
    _close(grads[0], grads[1], torch.float64, scale=32)
    assert grads[0].abs().max() > 0.1  # init 1.0: a real gradient, not zeros on both sides


def test_the_kernel_lets_other_python_threads_run(ext) -> None:
    """The extension releases the GIL (call_guard in csrc/hashgrid.cpp): while a worker thread
    runs forward passes, the main thread keeps ticking. Held, the worst gap between its 1 ms
    sleeps would be a whole call; released, it stays far below half of one (seen: 5 ms vs 450 ms)."""
    import threading
    import time

    from cloudstudio.nerf.hashgrid_cpp import hash_grid_cpp
    enc = HashGridEncoding(16, 2, 19, 16, 2048)
    x = torch.rand(1 << 18, 3, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        hash_grid_cpp(enc, x)
        start = time.perf_counter()
        hash_grid_cpp(enc, x)
        call = time.perf_counter() - start
    done = threading.Event()

    def work() -> None:
        with torch.no_grad():
            for _ in range(4):
                hash_grid_cpp(enc, x)
        done.set()

    worker = threading.Thread(target=work)
    last, worst = time.perf_counter(), 0.0
    worker.start()
    while not done.is_set():
        time.sleep(0.001)
        now = time.perf_counter()
        worst, last = max(worst, now - last), now
    worker.join()
    assert worst < 0.5 * call, f"main thread stalled {worst * 1e3:.0f} ms during {call * 1e3:.0f} ms calls"
