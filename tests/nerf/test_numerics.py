"""Hard numerical cases of DESIGN section 4: trunc_exp, contraction, volume rendering."""

from __future__ import annotations

import math

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from cloudstudio.nerf.activations import trunc_exp
from cloudstudio.nerf.contraction import contract, to_unit_cube
from cloudstudio.nerf.render import (render_accumulation, render_expected_depth, render_median_depth,
                                     render_rgb, render_weights, weights_and_transmittance)

FAST = settings(max_examples=60, deadline=None)


# ---------------------------------------------------------------- trunc_exp
def test_trunc_exp_forward_is_exp_and_gradient_is_clamped() -> None:
    x = torch.tensor([-3.0, 0.0, 2.0, 15.0, 20.0, 80.0, 1e4], requires_grad=True)
    y = trunc_exp(x)
    torch.testing.assert_close(y[:3], torch.exp(x[:3]))
    (g,) = torch.autograd.grad(y.sum(), x)
    assert torch.isfinite(g).all()
    torch.testing.assert_close(g[:4], torch.exp(x[:4]).detach())
    torch.testing.assert_close(g[4:], torch.full((3,), math.exp(15.0)))  # exp(min(x, 15))


@FAST
@given(st.floats(-1e30, 1e30, allow_nan=False))
def test_trunc_exp_gradient_finite_for_any_input(v: float) -> None:
    x = torch.tensor([v], requires_grad=True)
    (g,) = torch.autograd.grad(trunc_exp(x).sum(), x)
    assert torch.isfinite(g).all() and g.item() >= 0


# ---------------------------------------------------------------- contraction
def test_contraction_known_answers() -> None:
    x = torch.tensor([[0.5, -0.2, 0.1], [2.0, 1.0, 0.0], [0.0, 0.0, -4.0], [1e30, 0.0, 1e29]])
    y = contract(x)
    torch.testing.assert_close(y[0], x[0])  # inside the unit cube: identity
    # |x|_inf = 2: (2 - 1/2) * x / 2 = 0.75 x
    torch.testing.assert_close(y[1], torch.tensor([1.5, 0.75, 0.0]))
    torch.testing.assert_close(y[2], torch.tensor([0.0, 0.0, -1.75]))
    torch.testing.assert_close(y[3], torch.tensor([2.0, 0.0, 0.2]))  # (2 - 1e-30) x / 1e30
    assert to_unit_cube(y).min() >= 0 and to_unit_cube(y).max() <= 1


coord = st.one_of(st.floats(-1e30, 1e30, allow_nan=False), st.floats(-1e-30, 1e-30),
                  st.sampled_from([0.0, 1.0, -1.0, 1e30, -1e30]))


@FAST
@given(st.tuples(coord, coord, coord))
def test_contraction_finite_with_finite_gradients(p) -> None:
    x = torch.tensor([p], dtype=torch.float32, requires_grad=True)
    y = contract(x)
    (g,) = torch.autograd.grad(y.sum(), x)
    assert torch.isfinite(y).all() and torch.isfinite(g).all()
    assert y.abs().max() <= 2.0


def test_contraction_gradient_at_zero_is_identity() -> None:
    x = torch.zeros(1, 3, requires_grad=True)
    (g,) = torch.autograd.grad(contract(x).sum(), x)
    torch.testing.assert_close(g, torch.ones(1, 3))


# ---------------------------------------------------------------- rendering
def test_single_sample_ln2_gives_half_weight() -> None:
    # sigma * delta = ln 2 -> alpha = 1 - e^{-ln 2} = 1/2, T_0 = 1 -> w = 1/2
    w = render_weights(torch.tensor([[math.log(2.0)]]), torch.tensor([[1.0]]))
    torch.testing.assert_close(w, torch.tensor([[0.5]]))


def test_two_samples_arithmetic() -> None:
    # tau = (ln 2, ln 4): alpha = (1/2, 3/4); T = (1, e^{-ln 2} = 1/2); w = (1/2, 3/8); acc = 7/8
    sigma = torch.tensor([[math.log(2.0), 2 * math.log(4.0)]])
    delta = torch.tensor([[1.0, 0.5]])
    w, t = weights_and_transmittance(sigma, delta)
    torch.testing.assert_close(w, torch.tensor([[0.5, 0.375]]))
    torch.testing.assert_close(t, torch.tensor([[1.0, 0.5]]))
    rgb = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]])
    # last_sample background = green fills 1 - 7/8: (0.5, 0.375 + 0.125, 0)
    torch.testing.assert_close(render_rgb(rgb, w), torch.tensor([[0.5, 0.5, 0.0]]))
    torch.testing.assert_close(render_rgb(rgb, w, "white"), torch.tensor([[0.625, 0.5, 0.125]]))
    steps = torch.tensor([[1.0, 3.0]])
    # expected depth = (0.5 * 1 + 0.375 * 3) / 0.875 = 1.857142...
    torch.testing.assert_close(render_expected_depth(w, steps), torch.tensor([1.625 / 0.875]))
    torch.testing.assert_close(render_median_depth(w, steps), torch.tensor([1.0]))  # cum 0.5 reached at 1


def test_empty_ray_depth_stays_in_range() -> None:
    w = torch.zeros(1, 4)
    steps = torch.tensor([[1.0, 2.0, 3.0, 4.0]])
    assert 1.0 <= render_expected_depth(w, steps).item() <= 4.0


extreme_sigma = st.one_of(st.floats(0, 1e10), st.sampled_from([0.0, 1e10, 1e-30]))
extreme_delta = st.one_of(st.floats(1e-8, 1e3), st.sampled_from([1e-8, 1e3]))


@FAST
@given(st.lists(st.tuples(extreme_sigma, extreme_delta), min_size=1, max_size=64))
def test_weights_finite_bounded_with_finite_gradients(samples) -> None:
    sigma = torch.tensor([[s for s, _ in samples]], requires_grad=True)
    delta = torch.tensor([[d for _, d in samples]], requires_grad=True)
    w = render_weights(sigma, delta)
    assert torch.isfinite(w).all() and (w >= 0).all()
    assert render_accumulation(w).item() <= 1.0 + 1e-6
    rgb = torch.rand(1, len(samples), 3)
    out = render_rgb(rgb, w) + render_expected_depth(w, torch.cumsum(delta, -1))[..., None]
    gs, gd = torch.autograd.grad(out.sum(), [sigma, delta])
    assert torch.isfinite(gs).all() and torch.isfinite(gd).all()


def test_weights_match_float64_closed_form() -> None:
    g = torch.Generator().manual_seed(1)
    sigma = torch.rand(8, 32, generator=g, dtype=torch.float64) * 5
    delta = torch.rand(8, 32, generator=g, dtype=torch.float64) * 0.1
    tau = sigma * delta
    # w_i = exp(-sum_{j<i} tau_j) - exp(-sum_{j<=i} tau_j)
    c = torch.cumsum(tau, -1)
    expected = torch.exp(-(c - tau)) - torch.exp(-c)
    torch.testing.assert_close(render_weights(sigma, delta), expected)
    torch.testing.assert_close(render_accumulation(expected), 1 - torch.exp(-c[:, -1]))
