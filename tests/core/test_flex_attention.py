"""The CUDA path, checked on the CPU: flex_attention + block mask equals the CPU path (forward); bf16 autocast trains.

flex_attention has no CPU backward in torch 2.13; its backward and speed are checked on a GPU by
benchmarks/gpu_flex_check.py.
"""
import warnings

import pytest
import torch

from torchrl_lpt.modules import TrajectoryGenerator, attention, sliding_window_attention
from torchrl_lpt.modules.attention import flex_attention_available, flex_window_attention

needs_flex = pytest.mark.skipif(not flex_attention_available(), reason="torch has no flex_attention")


@pytest.fixture(autouse=True)
def _quiet():
    with warnings.catch_warnings():  # eager flex_attention warns that it is not compiled: that is the point here
        warnings.simplefilter("ignore")
        yield


@needs_flex
@pytest.mark.parametrize("L,window,n_heads", [(7, 1, 1), (40, 4, 2), (41, 5, 1), (130, 8, 4), (300, 32, 2)])
@pytest.mark.parametrize("state_queries", [False, True])
def test_flex_window_attention_equals_the_blocked_kernel(L, window, n_heads, state_queries):
    q, k, v = (torch.randn(2, n_heads, L, 8) for _ in range(3))
    ref = sliding_window_attention(q, k, v, window)
    ref = ref[:, :, 0::2] if state_queries else ref
    out = flex_window_attention(q, k, v, window, state_queries=state_queries)
    assert out.shape == ref.shape
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)


@needs_flex
def test_flex_padding_to_buckets_changes_nothing():
    # the compiled path pads the length to a multiple of 128; eager flex shows that padding is exact
    q, k, v = (torch.randn(1, 2, 77, 4) for _ in range(3))
    plain = flex_window_attention(q, k, v, 3, compiled=False)
    Lp = 128
    pad = [torch.nn.functional.pad(t, (0, 0, 0, Lp - 77)) for t in (q, k, v)]
    padded = flex_window_attention(*pad, 3, compiled=False)[:, :, :77]
    torch.testing.assert_close(plain, padded, rtol=1e-6, atol=1e-6)
    assert attention._FLEX_BUCKET == Lp


@needs_flex
@pytest.mark.parametrize("n_layers,K,T", [(1, 32, 50), (3, 8, 61), (2, 64, 20)])
def test_generator_on_flex_equals_the_cpu_path(n_layers, K, T):
    kw = dict(latent_shape=(2, 8), context_length=K, hidden=32, n_layers=n_layers, n_heads=4, max_timestep=128)
    cpu = TrajectoryGenerator(5, 3, attention="blocked", **kw).eval()
    flex = TrajectoryGenerator(5, 3, attention="flex", **kw).eval()
    flex.load_state_dict(cpu.state_dict())
    obs, act, z = torch.randn(3, T, 5), torch.randn(3, T, 3), torch.randn(3, 2, 8)
    mask = torch.arange(T)[None] < torch.tensor([T, T // 2, 3])[:, None]
    with torch.no_grad():
        torch.testing.assert_close(flex(obs, act, z), cpu(obs, act, z), rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(flex.log_prob(obs, act, z, mask), cpu.log_prob(obs, act, z, mask),
                                   rtol=1e-5, atol=1e-4)


def test_auto_is_the_blocked_kernel_on_the_cpu_and_bad_names_are_refused():
    g = TrajectoryGenerator(5, 3, latent_shape=(2, 8), context_length=8, hidden=16, n_layers=1)
    x = torch.randn(1, 20, 16)
    assert not g.blocks[0].attn._flex(x)
    with pytest.raises(ValueError, match=r"attention must be one of \('auto', 'blocked', 'flex'\), got 'sdpa'"):
        TrajectoryGenerator(5, 3, attention="sdpa")


def test_bf16_autocast_trains_and_changes_the_numerics_only():
    from test_train import CFG, toy

    from torchrl_lpt.train import train

    fp32 = train(toy(), CFG, steps=2, seed=0, progress=False)
    bf16 = train(toy(), CFG, steps=2, seed=0, progress=False, bf16=True)
    assert all(p.dtype == torch.float32 for p in bf16.loss.parameters())
    assert bf16.chains()["z0_chain"].dtype == torch.float32 and bf16.chains()["z0_chain_valid"].any()
    a, b = fp32.history[-1]["train/loss_action"], bf16.history[-1]["train/loss_action"]
    assert a != b and abs(a - b) < 0.05 * abs(a)  # bf16 rounding, not another computation


def test_the_config_picks_the_kernel():
    from test_train import CFG, toy

    from torchrl_lpt.config import apply_overrides
    from torchrl_lpt.factory import build_loss, dataset_spec

    spec = dataset_spec(toy())
    for name in ("auto", "blocked", "flex"):
        gen = build_loss(spec, apply_overrides(CFG, [f"attention={name}"])).trajectory_generator.module
        assert {b.attn.backend for b in gen.blocks} == {name}
    with pytest.raises(ValueError, match="LPTConfig.attention='sdpa' is invalid: expected 'auto', 'blocked' or"):
        apply_overrides(CFG, ["attention=sdpa"])
