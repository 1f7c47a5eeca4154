"""Losses against known answers and a brute-force envelope."""

from __future__ import annotations

import torch

from cloudstudio.nerf.losses import distortion_loss, interlevel_loss, lossfun_distortion, outer, rgb_loss


def test_rgb_loss_is_mse() -> None:
    # errors 0.1, -0.2, 0.3, 0 -> (0.01 + 0.04 + 0.09 + 0) / 4 = 0.035
    p = torch.tensor([[0.6, 0.3], [0.8, 0.5]])
    t = torch.tensor([[0.5, 0.5], [0.5, 0.5]])
    torch.testing.assert_close(rgb_loss(p, t), torch.tensor(0.035))


def test_distortion_single_interval() -> None:
    # one interval [0.2, 0.5] with weight 0.8: inter = 0, intra = 1/3 * 0.8^2 * 0.3 = 0.064
    torch.testing.assert_close(lossfun_distortion(torch.tensor([[0.2, 0.5]]), torch.tensor([[0.8]])),
                               torch.tensor([0.064]))


def test_distortion_two_intervals() -> None:
    # edges 0, 1, 3; w = 0.5, 0.25; mid-points 0.5, 2: inter = 2 * 0.5 * 0.25 * 1.5 = 0.375,
    # intra = (0.25 * 1 + 0.0625 * 2) / 3 = 0.125 -> 0.5; second ray all zero -> 0; mean 0.25
    t = torch.tensor([[0.0, 1.0, 3.0], [0.0, 1.0, 3.0]])
    w = torch.tensor([[0.5, 0.25], [0.0, 0.0]])
    torch.testing.assert_close(lossfun_distortion(t, w), torch.tensor([0.5, 0.0]))
    torch.testing.assert_close(distortion_loss(w, t), torch.tensor(0.25))


def _outer_bruteforce(t0, t1, y1):
    out = torch.zeros(t0.shape[-1] - 1, dtype=y1.dtype)
    for i in range(t0.shape[-1] - 1):
        a, b = t0[i], t0[i + 1]
        for j in range(t1.shape[-1] - 1):
            c, d = t1[j], t1[j + 1]
            if c < b and d > a:  # open intervals overlap
                out[i] += y1[j]
    return out


def test_outer_matches_bruteforce_overlap_sum() -> None:
    g = torch.Generator().manual_seed(0)
    for _ in range(20):
        t0 = torch.cat([torch.zeros(1), torch.sort(torch.rand(7, generator=g)).values, torch.ones(1)]).double()
        t1 = torch.cat([torch.zeros(1), torch.sort(torch.rand(4, generator=g)).values, torch.ones(1)]).double()
        y1 = torch.rand(5, generator=g, dtype=torch.float64)
        got = outer(t0[None, :-1], t0[None, 1:], t1[None, :-1], t1[None, 1:], y1[None])[0]
        torch.testing.assert_close(got, _outer_bruteforce(t0, t1, y1))


def test_interlevel_known_answers() -> None:
    t = torch.tensor([[0.0, 0.5, 1.0]])
    w = torch.tensor([[0.5, 0.5]])
    env_t = torch.tensor([[0.0, 1.0]])
    # envelope 0.6 >= each 0.5 -> 0
    torch.testing.assert_close(interlevel_loss([torch.tensor([[0.6]]), w], [env_t, t]), torch.tensor(0.0))
    # envelope 0.3: excess 0.2 each -> 0.2^2 / 0.5 = 0.08 per interval, mean 0.08
    torch.testing.assert_close(interlevel_loss([torch.tensor([[0.3]]), w], [env_t, t]), torch.tensor(0.08),
                               rtol=1e-5, atol=0)
    # two proposals add up: 0 + 0.08
    torch.testing.assert_close(
        interlevel_loss([torch.tensor([[0.6]]), torch.tensor([[0.3]]), w], [env_t, env_t, t]),
        torch.tensor(0.08), rtol=1e-5, atol=0)


def test_interlevel_gradient_reaches_only_the_proposal() -> None:
    wp = torch.tensor([[0.1, 0.1]], requires_grad=True)
    w = torch.tensor([[0.5, 0.4]], requires_grad=True)
    bins = torch.tensor([[0.0, 0.5, 1.0]])
    loss = interlevel_loss([wp, w], [bins, bins])
    loss.backward()
    assert w.grad is None or torch.all(w.grad == 0)
    assert (wp.grad < 0).all()  # raising the proposal lowers the loss
