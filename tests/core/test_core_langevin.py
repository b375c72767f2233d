"""The Langevin sampler against an analytic posterior, and the posterior energy against finite differences."""
import re

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from torchrl_lpt import LPTLoss, infer_plan, langevin_sample, plan_log_prob
from torchrl_lpt.modules import make_prior, make_return_head, make_trajectory_generator


class LinearReturnHead(nn.Module):
    """y ~ N(a . z0, sigma^2): with an identity prior the posterior of z0 is Gaussian in closed form."""

    def __init__(self, a, sigma):
        super().__init__()
        self.a, self.sigma = a, sigma

    def log_prob(self, y, z):
        return -0.5 * ((y - z.flatten(-2) @ self.a) / self.sigma) ** 2


@pytest.mark.parametrize("w", [1.0, 3.0])
def test_langevin_matches_analytic_gaussian_posterior(w):
    a, sigma, y = torch.tensor([1.0, 0.5, 0.0], dtype=torch.float64), 0.5, 1.2
    # p(z0 | y)^w with p0 = N(0, I): precision I + w a a^T / sigma^2, mean = Cov a w y / sigma^2
    precision = torch.eye(3, dtype=torch.float64) + w * torch.outer(a, a) / sigma**2
    cov = torch.linalg.inv(precision)
    mean = cov @ a * w * y / sigma**2

    prior = make_prior((1, 3), kind="identity")
    n = 6000
    target = plan_log_prob(prior, LinearReturnHead(a, sigma), torch.full((n,), y, dtype=torch.float64), w)
    z0 = torch.randn(n, 1, 3, dtype=torch.float64)
    z = langevin_sample(target, z0, n_steps=1500, step_size=0.005).z0.flatten(1)
    # Tolerances: Monte-Carlo error (~0.02 for n=6000) plus the O(s) bias of unadjusted Langevin (< 2%).
    torch.testing.assert_close(z.mean(0), mean, atol=0.04, rtol=0)
    torch.testing.assert_close(torch.cov(z.T), cov, atol=0.04, rtol=0.05)


def test_langevin_without_noise_is_gradient_ascent_to_the_mode():
    a, sigma, y = torch.tensor([1.0, -2.0], dtype=torch.float64), 1.0, 3.0
    precision = torch.eye(2, dtype=torch.float64) + torch.outer(a, a) / sigma**2
    mode = torch.linalg.solve(precision, a * y / sigma**2)
    target = plan_log_prob(make_prior((1, 2), kind="identity"), LinearReturnHead(a, sigma), torch.tensor([y], dtype=torch.float64))
    z = langevin_sample(target, torch.zeros(1, 1, 2, dtype=torch.float64), n_steps=500, step_size=0.05, noise=False).z0
    torch.testing.assert_close(z.flatten(), mode, atol=1e-6, rtol=0)


def test_steps_per_sample_freezes_finished_chains():
    target = lambda z: -0.5 * (z - 5).pow(2).flatten(1).sum(1)  # noqa: E731
    z0 = torch.zeros(3, 1, 2)
    out = langevin_sample(target, z0, n_steps=4, step_size=0.1, noise=False, steps_per_sample=torch.tensor([0, 1, 4])).z0
    assert torch.equal(out[0], z0[0])
    torch.testing.assert_close(out[1], torch.full((1, 2), 0.5))
    assert (out[2] > out[1]).all()


def _small_loss(discrete=False, **kw):
    latent = (2, 8)
    gen = make_trajectory_generator(3, 2, latent_shape=latent, context_length=3, hidden=16, n_layers=2, n_heads=2,
                                    max_timestep=32, dropout=0.0, discrete=discrete)
    return LPTLoss(make_prior(latent, dim=4, dim_mults=(1, 2)), gen, make_return_head(latent, hidden=16), **kw)


def _batch(B=3, T=7, discrete=False):
    action = torch.nn.functional.one_hot(torch.randint(0, 2, (B, T)), 2).float() if discrete else torch.randn(B, T, 2)
    return TensorDict({"observation": torch.randn(B, T, 3), "action": action, "return": torch.randn(B),
                       "mask": torch.ones(B, T, dtype=torch.bool)}, [B])


@pytest.mark.parametrize("discrete", [False, True])
def test_posterior_gradient_matches_finite_differences(discrete):
    loss = _small_loss(discrete).double()
    td = _batch(discrete=discrete).apply(lambda x: x.double() if x.is_floating_point() else x)
    log_post = loss.log_posterior(td)
    z0 = torch.randn(3, 2, 8, dtype=torch.float64, requires_grad=True)
    (grad,) = torch.autograd.grad(log_post(z0).sum(), z0)
    eps = 1e-6
    fd = torch.zeros_like(z0)
    with torch.no_grad():
        for idx in torch.cartesian_prod(torch.arange(2), torch.arange(8)):
            e = torch.zeros_like(z0)
            e[:, idx[0], idx[1]] = eps
            fd[:, idx[0], idx[1]] = (log_post(z0 + e) - log_post(z0 - e)) / (2 * eps)
    torch.testing.assert_close(grad, fd, rtol=1e-5, atol=1e-6)


def test_sampling_leaves_no_parameter_gradients():
    loss = _small_loss()
    loss.sample_posterior(_batch())
    assert all(p.grad is None for p in loss.parameters())


def test_extreme_targets_are_refused_and_long_runs_stay_finite():
    from torchrl_lpt.modules import make_prior, make_return_head

    latent = (2, 8)
    prior, head = make_prior(latent, "mlp"), make_return_head(latent, hidden=16, return_scale=100.0).module
    for y in (1e6, -1e6):  # before: |z0| ~ 1e5, planning far outside the prior
        expected = re.escape(f"target return y={y:g}") + r" is 1e\+04 return scales.*\[-10000, 10000\]"
        with pytest.raises(ValueError, match=expected):
            infer_plan(prior, head, torch.full((3,), y), latent, n_steps=5, step_size=0.045)
    z0 = infer_plan(prior, head, torch.tensor([165.0, 5e3, -5e3]), latent, n_steps=1500, step_size=0.045,
                    guidance_weight=3.0)
    assert torch.isfinite(z0).all()


def test_a_diverging_plan_is_a_clear_error():
    from torchrl_lpt.modules import make_prior, make_return_head

    latent = (2, 8)
    prior, head = make_prior(latent, "mlp"), make_return_head(latent, hidden=16).module
    with pytest.raises(FloatingPointError, match="planning diverged.*lower the step size"):
        infer_plan(prior, head, torch.zeros(2), latent, n_steps=50, step_size=1e30)


def test_row_chunks_in_any_row_order_give_the_batch_order_back():
    """RowChunks parts may be index tensors in any order (length groups), one part included: the values and the
    gradients come back in the batch's row order, as the plain target gives them."""
    from torchrl_lpt.langevin import RowChunks, _value_and_grad


    def target(z):  # row i's value reads row i only
        return (z.pow(2) * torch.arange(1.0, 4.0)).sum(-1) + z[:, 0]

    z = torch.randn(5, 3)
    ref_value, ref_grad = _value_and_grad(target, z)
    for parts in ([torch.tensor([3, 0, 4, 1, 2])], [torch.tensor([4, 2]), torch.tensor([0, 3, 1])],
                  [slice(0, 2), slice(2, 5)]):
        chunks = RowChunks([(rows, target) for rows in parts])
        value, grad = _value_and_grad(chunks, z)
        torch.testing.assert_close(value, ref_value)
        torch.testing.assert_close(grad, ref_grad)
        torch.testing.assert_close(chunks(z), target(z))
