"""The generator's finite context: sliding-window attention vs a dense masked reference, causality."""
import pytest
import torch
import torch.nn.functional as F

from torchrl_lpt.modules import TrajectoryGenerator, sliding_window_attention


def dense_reference(q, k, v, window):
    # Built from the definition, independently of the module's own mask helper.
    L = q.shape[-2]
    i = torch.arange(L)[:, None]
    j = torch.arange(L)[None, :]
    allowed = (j <= i) & (j // 2 > i // 2 - window)
    scores = q @ k.transpose(-1, -2) / q.shape[-1] ** 0.5
    scores = scores.masked_fill(~allowed, float("-inf"))
    return torch.softmax(scores, -1) @ v


@pytest.mark.parametrize("L,window", [(1, 1), (7, 1), (8, 2), (37, 3), (64, 32), (130, 8), (2 * 101, 16)])
def test_sliding_window_equals_dense(L, window):
    q, k, v = (torch.randn(2, 3, L, 8, dtype=torch.float64) for _ in range(3))
    out = sliding_window_attention(q, k, v, window)
    torch.testing.assert_close(out, dense_reference(q, k, v, window), rtol=1e-10, atol=1e-10)


def test_sliding_window_gradients_equal_dense():
    q, k, v = (torch.randn(1, 2, 50, 4, dtype=torch.float64, requires_grad=True) for _ in range(3))
    g1 = torch.autograd.grad(sliding_window_attention(q, k, v, 5).pow(2).sum(), (q, k, v))
    g2 = torch.autograd.grad(dense_reference(q, k, v, 5).pow(2).sum(), (q, k, v))
    for a, b in zip(g1, g2):
        torch.testing.assert_close(a, b)


# The blocked kernel's backward is hand-written (modules/attention.py): its values and gradients
# against the dense definition, on the strided q, k, v views of a fused projection as the generator
# passes them, and against finite differences.
@pytest.mark.parametrize("L,window,n_heads", [(9, 1, 1), (40, 4, 2), (41, 5, 1), (64, 8, 4), (200, 3, 2)])
@pytest.mark.parametrize("state_queries", [False, True])
def test_blocked_kernel_equals_dense_values_and_gradients(L, window, n_heads, state_queries):
    B, hd = 2, 4
    x = torch.randn(B, L, 3 * n_heads * hd, dtype=torch.float64, requires_grad=True)
    q, k, v = (t.view(B, L, n_heads, hd).transpose(1, 2) for t in x.chunk(3, -1))  # (B, nh, L, hd) views
    out = sliding_window_attention(q, k, v, window, state_queries=state_queries)
    ref = dense_reference(q, k, v, window)
    ref = ref[:, :, 0::2] if state_queries else ref
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-10)
    w = torch.randn_like(ref)
    g1, = torch.autograd.grad((out * w).sum(), x)
    g2, = torch.autograd.grad((ref * w).sum(), x)
    torch.testing.assert_close(g1, g2, rtol=1e-9, atol=1e-10)


@pytest.mark.parametrize("state_queries", [False, True])
def test_blocked_kernel_gradcheck(state_queries):
    q, k, v = (torch.randn(2, 2, 13, 3, dtype=torch.float64, requires_grad=True) for _ in range(3))
    assert torch.autograd.gradcheck(lambda *t: sliding_window_attention(*t, 2, state_queries=state_queries), (q, k, v))


def test_window_below_one_is_an_error():
    q = torch.randn(1, 1, 4, 2)
    with pytest.raises(ValueError, match="window"):
        sliding_window_attention(q, q, q, 0)
    with pytest.raises(ValueError, match="context_length"):
        TrajectoryGenerator(3, 2, context_length=0)


def _gen(K, n_layers, **kw):
    g = TrajectoryGenerator(3, 2, latent_shape=(2, 4), context_length=K, hidden=16, n_layers=n_layers,
                            n_heads=2, max_timestep=64, **kw).double().eval()
    return g


@pytest.mark.parametrize("K,n_layers", [(1, 1), (4, 3), (5, 2), (8, 3)])
def test_prediction_depends_only_on_last_K_steps(K, n_layers):
    g = _gen(K, n_layers)
    T, t = 20, 12
    obs, act, z = torch.randn(1, T, 3).double(), torch.randn(1, T, 2).double(), torch.randn(1, 2, 4).double()
    base = g(obs, act, z)[0, t]
    obs2, act2 = obs.clone(), act.clone()
    # future: a_t itself and everything after step t
    act2[:, t:] = torch.randn_like(act2[:, t:])
    obs2[:, t + 1:] = torch.randn_like(obs2[:, t + 1:])
    # the past outside the window: steps <= t - K (and the action a_{t-K+1..} is inside)
    obs2[:, : t - K + 1] = torch.randn_like(obs2[:, : t - K + 1])
    act2[:, : t - K + 1] = torch.randn_like(act2[:, : t - K + 1])
    assert torch.equal(g(obs2, act2, z)[0, t], base)
    # ... while the oldest step inside the window does matter
    obs3 = obs.clone()
    obs3[:, t - K + 1] += 1.0
    assert not torch.equal(g(obs3, act, z)[0, t], base)


def test_explicit_attention_window_widens_receptive_field():
    g = _gen(4, 2, attention_window=4)  # each layer sees 4 steps: receptive field 7
    assert g.receptive_field == 7
    T, t = 20, 15
    obs, act, z = torch.randn(1, T, 3).double(), torch.randn(1, T, 2).double(), torch.randn(1, 2, 4).double()
    base = g(obs, act, z)[0, t]
    obs2 = obs.clone()
    obs2[:, : t - 7 + 1] += 1.0
    assert torch.equal(g(obs2, act, z)[0, t], base)
    obs2[:, t - 7 + 1] += 1.0
    assert not torch.equal(g(obs2, act, z)[0, t], base)


def test_z_changes_predictions():
    g = _gen(4, 2)
    obs, act = torch.randn(1, 10, 3).double(), torch.randn(1, 10, 2).double()
    a = g(obs, act, torch.zeros(1, 2, 4).double())
    b = g(obs, act, torch.ones(1, 2, 4).double())
    assert not torch.allclose(a, b)
