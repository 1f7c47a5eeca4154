"""Hash grid against its slow reference (outputs and gradients), known answers, SH basis."""

from __future__ import annotations

import math

import pytest
import torch

from cloudstudio.nerf.encodings import (HashGridEncoding, hash_grid_reference, level_resolutions, sh_encode,
                                        sh_encode_nerfstudio_torch)


def _grid(**kw) -> HashGridEncoding:
    torch.manual_seed(0)
    enc = HashGridEncoding(init_scale=1.0, **kw).double()  # big init so differences would show
    return enc


def test_level_resolutions_nerfacto() -> None:
    res = level_resolutions(16, 16, 2048)
    # b = (2048/16)^(1/15) = 128^(1/15) = 2^(7/15); N_l = floor(16 * 2^(7 l / 15))
    assert res[0] == 16 and res[-1] == 2048
    assert res[1] == math.floor(16 * 2 ** (7 / 15))  # 22
    assert res == sorted(res)


def test_dense_and_hashed_levels_are_chosen_by_table_size() -> None:
    enc = HashGridEncoding(num_levels=16, log2_hashmap_size=19, base_res=16, max_res=2048)
    # (N+1)^3 <= 2^19 = 524288 <=> N + 1 <= 80.6: levels with N <= 79 are dense
    for n, dense, size in zip(enc.resolutions, enc.dense_levels, enc.level_sizes):
        assert dense == ((n + 1) ** 3 <= 2**19)
        assert size == ((n + 1) ** 3 if dense else 2**19)
    assert enc.dense_levels[0] and not enc.dense_levels[-1]
    assert enc.table.shape == (sum(enc.level_sizes), 2)


def test_all_levels_hashed_is_nerfstudios_torch_layout() -> None:
    enc = _grid(num_levels=4, features_per_level=2, log2_hashmap_size=10, base_res=4, max_res=32,
                dense_coarse_levels=False)
    assert enc.dense_levels == [False] * 4  # level 0 (N = 4, 125 vertices) would fit 1024 densely
    assert enc.level_offsets == [0, 1024, 2048, 3072] and enc.table.shape == (4096, 2)
    # a coarse vertex's row is its primes hash in its level's block (nerfstudio: hash + l * T)
    idx = enc.corner_indices(torch.tensor([[[1, 2, 3]] * 4]))[0, :, 0]
    h = (1 ^ (2 * 2654435761) ^ (3 * 805459861)) % 1024
    assert idx.tolist() == [h, 1024 + h, 2048 + h, 3072 + h]
    x = torch.rand(50, 3, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    torch.testing.assert_close(enc(x), hash_grid_reference(enc, x))


@pytest.mark.parametrize("n_points,levels,log2,base,top", [
    (1, 2, 8, 2, 4), (37, 4, 10, 4, 32), (200, 6, 12, 8, 128), (64, 3, 6, 16, 64)])
def test_hash_grid_matches_reference_outputs_and_gradients(n_points, levels, log2, base, top) -> None:
    enc = _grid(num_levels=levels, features_per_level=2, log2_hashmap_size=log2, base_res=base, max_res=top)
    assert any(not d for d in enc.dense_levels) or top <= 16  # the hashed path is exercised
    g = torch.Generator().manual_seed(n_points)
    x = torch.rand(n_points, 3, generator=g, dtype=torch.float64)
    x[0] = torch.tensor([0.0, 1.0, 0.5], dtype=torch.float64)  # both faces of the cube
    x1, x2 = x.clone().requires_grad_(True), x.clone().requires_grad_(True)
    out, ref = enc(x1), hash_grid_reference(enc, x2)
    torch.testing.assert_close(out, ref)
    up = torch.randn(out.shape, generator=g, dtype=torch.float64)
    gx1, gt1 = torch.autograd.grad((out * up).sum(), [x1, enc.table])
    gx2, gt2 = torch.autograd.grad((ref * up).sum(), [x2, enc.table])
    torch.testing.assert_close(gx1, gx2)
    torch.testing.assert_close(gt1, gt2)


def test_dense_level_reproduces_a_linear_function_exactly() -> None:
    # Trilinear interpolation is exact for affine functions: store f(v) = 2 v_x - v_y + 3 v_z + 1
    # (v = vertex / N) at every vertex of a dense level; the encoding must return f(x) anywhere.
    enc = HashGridEncoding(num_levels=1, features_per_level=1, log2_hashmap_size=12, base_res=8, max_res=8).double()
    n = 8
    assert enc.dense_levels == [True]
    k, j, i = torch.meshgrid(torch.arange(n + 1), torch.arange(n + 1), torch.arange(n + 1), indexing="ij")
    v = torch.stack([i, j, k], -1).reshape(-1, 3).double() / n  # row = i + j(N+1) + k(N+1)^2
    with torch.no_grad():
        enc.table[:, 0] = 2 * v[:, 0] - v[:, 1] + 3 * v[:, 2] + 1
    x = torch.rand(50, 3, dtype=torch.float64)
    torch.testing.assert_close(enc(x)[:, 0], 2 * x[:, 0] - x[:, 1] + 3 * x[:, 2] + 1)


def test_hash_index_uses_instant_ngp_primes() -> None:
    enc = HashGridEncoding(num_levels=1, features_per_level=1, log2_hashmap_size=4, base_res=64, max_res=64)
    assert enc.dense_levels == [False]
    idx = enc.corner_indices(torch.tensor([3, 5, 7]).view(1, 1, 3))[0, 0]
    # corner c = dx + 2 dy + 4 dz of cell (3, 5, 7): ((3+dx) * 1) ^ ((5+dy) * 2654435761) ^ ((7+dz) * 805459861)
    # mod 16, computed with Python ints
    expected = [((3 + (c & 1)) ^ ((5 + (c >> 1 & 1)) * 2654435761) ^ ((7 + (c >> 2 & 1)) * 805459861)) % 16
                for c in range(8)]
    assert idx.tolist() == expected


def test_bad_shape_raises_value_error() -> None:
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        HashGridEncoding(num_levels=2, log2_hashmap_size=8, base_res=2, max_res=4)(torch.zeros(4, 2))


def test_sh_constant_band_and_count() -> None:
    d = torch.nn.functional.normalize(torch.randn(10, 3), dim=-1)
    sh = sh_encode(d, 4)
    assert sh.shape == (10, 16)
    torch.testing.assert_close(sh[:, 0], torch.full((10,), 0.28209479))  # 1 / (2 sqrt(pi))
    # band 1 at d = +z: Y_1^0 = sqrt(3 / (4 pi)) = 0.48860251, the others 0
    torch.testing.assert_close(sh_encode(torch.tensor([[0.0, 0.0, 1.0]]), 2)[0],
                               torch.tensor([0.28209479, 0.0, 0.48860251, 0.0]))


def test_nerfstudio_torch_sh_known_values() -> None:
    # nerfstudio 1.1.5's torch path: its basis (Y1 = +0.4886 y, +0.4886 z, +0.4886 x, ...) at
    # (d + 1) / 2; d = -z -> (0.5, 0.5, 0)
    torch.testing.assert_close(sh_encode_nerfstudio_torch(torch.tensor([[0.0, 0.0, -1.0]]), 2)[0],
                               torch.tensor([0.28209479, 0.24430126, 0.0, 0.24430126]))
    # band 2 at d = +x -> (1, 0.5, 0.5): 1.0925 x y, 1.0925 y z, 0.3154 (3 z^2 - 1), 1.0925 x z, 0.5463 (x^2 - y^2)
    band2 = sh_encode_nerfstudio_torch(torch.tensor([[1.0, 0.0, 0.0]]), 3)[0, 4:]
    torch.testing.assert_close(band2, torch.tensor([0.54627422, 0.27313711, -0.07884789, 0.54627422, 0.40970566]))


def test_sh_is_orthonormal_on_the_sphere() -> None:
    # Fibonacci-sphere quadrature: (4 pi / M) sum_m Y_i(d_m) Y_j(d_m) ~ delta_ij
    m = 20000
    k = torch.arange(m, dtype=torch.float64) + 0.5
    z = 1 - 2 * k / m
    phi = math.pi * (1 + 5**0.5) * k
    r = torch.sqrt(1 - z * z)
    d = torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], -1)
    y = sh_encode(d, 4)
    gram = 4 * math.pi / m * y.T @ y
    torch.testing.assert_close(gram, torch.eye(16, dtype=torch.float64), atol=2e-3, rtol=0)
