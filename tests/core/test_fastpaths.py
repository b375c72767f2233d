"""Every fast path equals its reference: generator, prefix reuse, Langevin, KV-cache acting, Mish.

The blocked attention kernel's own equality tests (values, gradients, gradcheck) are in test_core_attention.py."""
import sys
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from torchrl_lpt import LPTLoss
from torchrl_lpt.actor import LPTActor
from torchrl_lpt.modules import TrajectoryGenerator, make_prior, make_return_head, make_trajectory_generator
from torchrl_lpt.modules.cache import TrajectoryKVCache
from torchrl_lpt.modules.prior import mish as lean_mish

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # benchmarks/ lives at the repo root
from benchmarks.reference import (DenseReferenceGenerator, blocked_attention_autograd,  # noqa: E402
                                  blocked_attention_sdpa, swapped_kernels)


@pytest.mark.parametrize("kernel", [blocked_attention_autograd, blocked_attention_sdpa])
@pytest.mark.parametrize("L,window,n_heads,state_queries", [(7, 4, 1, False), (41, 5, 2, True), (200, 3, 4, False)])
def test_benchmark_alternatives_to_the_blocked_kernel_equal_it(kernel, L, window, n_heads, state_queries):
    """benchmarks/bench_kernels.py times these against the hand-written backward: the same values and gradients."""
    from torchrl_lpt.modules import sliding_window_attention

    q, k, v = (torch.randn(2, n_heads, L, 4, dtype=torch.float64, requires_grad=True) for _ in range(3))
    ref = sliding_window_attention(q, k, v, window, state_queries=state_queries)
    out = kernel(q, k, v, window, state_queries=state_queries)
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-12)
    w = torch.randn_like(ref)
    for a, b in zip(torch.autograd.grad((out * w).sum(), (q, k, v)), torch.autograd.grad((ref * w).sum(), (q, k, v))):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12)


def test_swapped_kernels_reach_the_model_and_are_restored():
    import torchrl_lpt.modules.generator as generator_module
    import torchrl_lpt.modules.prior as prior_module

    before = (generator_module.sliding_window_attention, prior_module.mish)
    with swapped_kernels(attention="autograd", mish="aten"):
        assert generator_module.sliding_window_attention is blocked_attention_autograd
        assert prior_module.mish is F.mish
    assert (generator_module.sliding_window_attention, prior_module.mish) == before


def _gen(aw=None, K=8, n_layers=3, n_heads=2, **kw):
    return TrajectoryGenerator(3, 2, latent_shape=(2, 4), context_length=K, hidden=16, n_layers=n_layers,
                               n_heads=n_heads, attention_window=aw, max_timestep=128, **kw).double().eval()


@pytest.mark.parametrize("aw,K,n_layers,n_heads,T", [(None, 8, 3, 2, 50), (4, 8, 3, 1, 50), (None, 5, 1, 1, 33),
                                                      (None, 64, 3, 1, 70), (None, 8, 2, 2, 3)])
def test_generator_equals_dense_reference(aw, K, n_layers, n_heads, T):
    g = _gen(aw, K, n_layers, n_heads)
    ref = DenseReferenceGenerator(g)
    obs, act = torch.randn(2, T, 3, dtype=torch.float64), torch.randn(2, T, 2, dtype=torch.float64)
    z = torch.randn(2, 2, 4, dtype=torch.float64, requires_grad=True)
    a, b = g(obs, act, z), ref(obs, act, z)
    torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
    params = [z, *g.parameters()]
    ga = torch.autograd.grad(a.pow(2).sum(), params, allow_unused=True)
    gb = torch.autograd.grad(b.pow(2).sum(), params, allow_unused=True)
    for x, y in zip(ga, gb):
        assert (x is None) == (y is None)
        if x is not None:
            torch.testing.assert_close(x, y, rtol=1e-8, atol=1e-12)


@pytest.mark.parametrize("window,n", [(3, 2), (8, 2), (4, 5)])
def test_block_step_equals_the_block_on_the_whole_sequence(window, n):
    """The KV-cache step's block API: the newest n tokens against the keys/values of the ones before
    give the block's full-sequence output at those tokens (and leave their own keys/values in kv)."""
    from torchrl_lpt.modules import sliding_window_mask
    from torchrl_lpt.modules.cache import block_step

    block = _gen(aw=window, n_layers=1).blocks[0]
    B, L, h = 2, 13, 16
    x, zt = torch.randn(B, L, h, dtype=torch.float64), torch.randn(B, 2, h, dtype=torch.float64)
    full = block(x, zt)  # (B, L, h)
    _, k, v = block.attn.project(block.ln1(x))  # (B, nh, L, hd)
    merged = torch.stack([t.transpose(1, 2).reshape(B, L, h) for t in (k, v)], 1)  # (B, 2, L, h)
    kv = merged.clone()
    kv[:, :, -n:] = float("nan")  # the step writes the new tokens' keys/values itself
    allowed = sliding_window_mask(L, window)[-n:]  # (n, L)
    mask = torch.zeros(B, n, L, dtype=x.dtype).masked_fill_(~allowed, float("-inf"))
    latent_kv = block.cross.latent_kv(zt)
    out = block_step(block, x[:, -n:], kv, mask, latent_kv)
    torch.testing.assert_close(out, full[:, -n:], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(kv, merged, rtol=1e-12, atol=1e-12)
    last = block_step(block, x[:, -n:], kv, mask, latent_kv, last_only=True)
    torch.testing.assert_close(last, full[:, -1:], rtol=1e-12, atol=1e-12)


def test_log_prob_fn_reuses_the_prefix_only_when_exact():
    g = _gen()
    obs, act = torch.randn(3, 40, 3, dtype=torch.float64), torch.randn(3, 40, 2, dtype=torch.float64)
    mask = torch.arange(40)[None] < torch.tensor([40, 25, 7])[:, None]
    z = torch.randn(3, 2, 4, dtype=torch.float64, requires_grad=True)
    expected = g.log_prob(obs, act, z, mask)
    (g_expected,) = torch.autograd.grad(expected.sum(), z)
    for p in g.parameters():
        p.requires_grad_(False)
    fn = g.log_prob_fn(obs, act, mask)  # eval + frozen: the prefix is computed once
    for _ in range(2):
        lp = fn(z)
        torch.testing.assert_close(lp, expected, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(torch.autograd.grad(lp.sum(), z)[0], g_expected, rtol=1e-10, atol=1e-12)
    for p in g.parameters():
        p.requires_grad_(True)
    # trainable parameters: no cached prefix, parameter gradients flow through every call
    fn = g.log_prob_fn(obs, act, mask)
    grads = [torch.autograd.grad(fn(z).sum(), g.embed_state.weight)[0] for _ in range(2)]
    ref = torch.autograd.grad(g.log_prob(obs, act, z, mask).sum(), g.embed_state.weight)[0]
    for x in grads:
        torch.testing.assert_close(x, ref)
    # training mode (dropout): every call draws its own dropout, nothing is cached
    g2 = _gen(dropout=0.5).train()
    fn = g2.log_prob_fn(obs, act)
    with torch.no_grad():
        assert not torch.equal(fn(z), fn(z))


def _loss(generator_module, langevin_steps=3):
    latent = (2, 4)
    torch.manual_seed(0)
    prior, head = make_prior(latent, dim=4, dim_mults=(1, 2)), make_return_head(latent, hidden=8)
    return LPTLoss(prior, TensorDictModule(generator_module, ["observation", "action", "z"], ["action_pred"]), head,
                   langevin_steps=langevin_steps, langevin_step_size=0.05)


@pytest.mark.parametrize("aw", [None, 4])
def test_loss_and_langevin_equal_with_dense_reference(aw):
    g = _gen(aw, dropout=0.0).float().train()  # dropout draws differ between layouts; the math does not
    fast, dense = _loss(g), _loss(DenseReferenceGenerator(g))
    dense.prior.load_state_dict(fast.prior.state_dict())
    dense.return_head.load_state_dict(fast.return_head.state_dict())
    B, T = 3, 45
    td = TensorDict({"observation": torch.randn(B, T, 3), "action": torch.randn(B, T, 2), "return": torch.randn(B),
                     "mask": torch.arange(T)[None] < torch.tensor([45, 30, 12])[:, None]}, [B])
    outs = []
    for loss in (fast, dense):
        torch.manual_seed(1)
        out = loss(td)
        loss.zero_grad()
        (out["loss_action"] + out["loss_return"]).backward()
        outs.append((out, {n: p.grad.clone() for n, p in g.named_parameters()}))
        assert all(p.requires_grad for p in loss.parameters())  # restored after sampling
    (a, ga), (b, gb) = outs
    for key in ("z0", "loss_action", "loss_return", "energy_before", "energy_after"):
        torch.testing.assert_close(a[key], b[key], rtol=1e-4, atol=1e-5, msg=key)
    for name in ga:
        torch.testing.assert_close(ga[name], gb[name], rtol=1e-3, atol=1e-5, msg=name)


def test_sampling_freezes_parameters_and_leaves_no_gradients():
    loss = _loss(_gen().float())
    frozen = next(loss.prior.parameters())
    frozen.requires_grad_(False)  # a parameter the user froze stays frozen
    td = TensorDict({"observation": torch.randn(2, 20, 3), "action": torch.randn(2, 20, 2),
                     "return": torch.randn(2)}, [2])
    seen = []
    orig = loss._generator.log_prob_fn

    def spy(*args, **kw):
        seen.append([p.requires_grad for p in loss.parameters()])
        return orig(*args, **kw)

    loss._generator.log_prob_fn = spy
    loss.sample_posterior(td)
    assert seen and not any(seen[0])
    assert all(p.grad is None for p in loss.parameters())
    assert not frozen.requires_grad
    assert all(p.requires_grad for p in loss.parameters() if p is not frozen)


def _actor(K=5, n_layers=2, aw=None, kv_cache=True, **kw):
    latent = (2, 4)
    torch.manual_seed(0)
    gen = make_trajectory_generator(3, 2, latent_shape=latent, context_length=K, hidden=16, n_layers=n_layers,
                                    n_heads=2, max_timestep=64, attention_window=aw)
    for p in gen.parameters():  # weights large enough that every token visibly matters
        p.data.normal_(0, 0.3)
    return LPTActor(make_prior(latent), gen, make_return_head(latent), target_return=1.0, langevin_steps=2,
                    kv_cache=kv_cache, **kw).eval()


def _rollout(actor, obs, resets):
    """Step ``actor`` over ``obs`` [N, T, 3]; ``resets`` [N, T] bool marks episode starts (t=0 always)."""
    N, T, _ = obs.shape
    td = TensorDict({}, [N])
    actions, plans = [], []
    for t in range(T):
        td["observation"], td["is_init"] = obs[:, t], resets[:, t:t + 1]
        out = actor(td)
        actions.append(out["action"])
        plans.append(out["next", "lpt_z"])
        td = TensorDict({k: out["next", k] for k in actor.state_keys}, [N])
    return torch.stack(actions, 1), torch.stack(plans, 1)


def _segments_match_full_forward(actor, obs, resets, actions, plans, atol):
    gen = actor.generator
    for n in range(obs.shape[0]):
        starts = resets[n].nonzero().flatten().tolist() + [obs.shape[1]]
        for s, e in zip(starts[:-1], starts[1:]):
            with torch.no_grad():
                full = gen(obs[n:n + 1, s:e], actions[n:n + 1, s:e], plans[n:n + 1, s])
            torch.testing.assert_close(actions[n:n + 1, s:e], full, rtol=1e-5, atol=atol)


@pytest.mark.parametrize("K,n_layers", [(5, 2), (8, 3), (2, 1)])
def test_kv_cache_acting_equals_window_recompute_and_full_forward(K, n_layers):
    N, T = 3, 23
    obs = torch.randn(N, T, 3)
    resets = torch.zeros(N, T, dtype=torch.bool)
    resets[:, 0] = True
    resets[1, 9] = resets[2, 15] = True  # episodes restart at different times
    cached, recompute = _actor(K, n_layers), _actor(K, n_layers, kv_cache=False)
    recompute.load_state_dict(cached.state_dict())
    torch.manual_seed(3)
    a1, z1 = _rollout(cached, obs, resets)
    torch.manual_seed(3)
    a2, z2 = _rollout(recompute, obs, resets)
    assert torch.equal(z1, z2)
    torch.testing.assert_close(a1, a2, rtol=1e-5, atol=1e-6)
    _segments_match_full_forward(cached, obs, resets, a1, z1, atol=1e-6)


def test_kv_cache_follows_the_full_receptive_field():
    # attention_window=3 over 3 layers: receptive field 7 steps > K = 4; the cache reproduces the
    # training-time forward, which the K-step window recompute cannot
    actor = _actor(K=4, n_layers=3, aw=3)
    assert actor.generator.receptive_field == 7
    N, T = 2, 20
    obs, resets = torch.randn(N, T, 3), torch.zeros(N, T, dtype=torch.bool)
    resets[:, 0] = True
    actions, plans = _rollout(actor, obs, resets)
    _segments_match_full_forward(actor, obs, resets, actions, plans, atol=1e-6)


def test_stale_cache_at_episode_start_changes_nothing():
    actor = _actor()
    cache = actor.kv_cache
    g = actor.generator
    N = 4
    obs, prev = torch.randn(N, 3), torch.randn(N, 2)
    step = torch.tensor([0, 0, 1, 3])
    fresh = torch.zeros(N, *cache.state_shape())
    with torch.no_grad():
        z = cache.latent_kv(torch.randn(N, 2, 4))
        a, _ = cache.step(obs, prev, step, fresh, z)
        # slots before the episode start are masked exactly (weight 0), whatever they hold
        stale = fresh.clone()
        C = cache.length
        for n, t in enumerate(step.tolist()):
            stale[n, :, :, : C + 1 - 2 * t] = 1e3 * torch.randn_like(stale[n, :, :, : C + 1 - 2 * t])
        b, _ = cache.step(obs, prev, step, stale, z)
    assert torch.equal(a[:2], b[:2]) and torch.equal(a, b)
    assert isinstance(cache, TrajectoryKVCache) and g is cache.generator


def _first_step(actor, N=3):
    """The actor's first step on ``N`` fresh envs, and the tensordict of their second step."""
    td = TensorDict({"observation": torch.randn(N, 3), "is_init": torch.ones(N, 1, dtype=torch.bool)}, [N])
    with torch.no_grad():
        out = actor(td)
    nxt = TensorDict({k: out["next", k] for k in actor.state_keys}, [N])
    nxt["observation"], nxt["is_init"] = torch.randn(N, 3), torch.zeros(N, 1, dtype=torch.bool)
    return out, nxt


def test_kv_cache_in_rollout_is_removed_with_a_clear_error():
    with pytest.raises(TypeError, match="kv_cache_in_rollout was removed.*own LPTActor"):
        _actor(kv_cache_in_rollout=True)


def test_actor_held_cache_falls_back_to_the_window_for_envs_it_does_not_hold():
    actor, window = _actor(), _actor(kv_cache=False)
    window.load_state_dict(actor.state_dict())
    out, nxt = _first_step(actor)
    with torch.no_grad():
        ref = window(nxt.exclude("lpt_episode"))["action"]  # the window recompute, same plan and history
        first = actor(nxt.clone())["action"]  # from the actor's cache
        again = actor(nxt.clone())["action"]  # the same step twice: the cache row has moved on
        other = nxt.clone()
        other["lpt_episode"][1] += 1  # an episode the actor does not hold
        stray = actor(other)["action"]
    assert "lpt_kv" not in out.keys(True, True) and ("next", "lpt_kv") not in out.keys(True, True)
    for actions in (first, again, stray):
        torch.testing.assert_close(actions, ref, rtol=1e-5, atol=1e-6)


def test_kv_cache_in_a_collector():
    from torchrl.collectors import Collector
    from torchrl.envs import Compose, DoubleToFloat, GymEnv, InitTracker, SerialEnv, TransformedEnv
    from torchrl.envs.utils import ExplorationType

    latent = (2, 4)
    gen = make_trajectory_generator(3, 1, latent_shape=latent, context_length=4, hidden=16, n_layers=2, n_heads=2,
                                    max_timestep=64, action_low=-2.0, action_high=2.0)
    actor = LPTActor(make_prior(latent), gen, make_return_head(latent), target_return=1.0, langevin_steps=2).eval()
    make = lambda: TransformedEnv(GymEnv("Pendulum-v1"), Compose(InitTracker(), DoubleToFloat()))  # noqa: E731
    env = TransformedEnv(SerialEnv(2, make), actor.make_tensordict_primer())
    collector = Collector(env, actor, frames_per_batch=24, total_frames=24,
                          exploration_type=ExplorationType.DETERMINISTIC)
    batch = next(iter(collector))
    collector.shutdown()
    # the cache stays in the actor: the collected batch holds only the small per-env state
    assert not any("kv" in str(k) for k in batch.keys(True, True))
    with torch.no_grad():
        full = gen.module(batch["observation"], batch["action"], batch["next", "lpt_z"][:, 0])
    torch.testing.assert_close(batch["action"], full, rtol=1e-5, atol=1e-6)


def test_mish_equals_aten_mish():
    x = torch.cat([torch.linspace(-100, 100, 2001), torch.randn(1000) * 3]).double().requires_grad_()
    torch.testing.assert_close(lean_mish(x), F.mish(x), rtol=1e-12, atol=1e-12)
    g = torch.randn_like(x)
    torch.testing.assert_close(torch.autograd.grad(lean_mish(x), x, g)[0], torch.autograd.grad(F.mish(x), x, g)[0],
                               rtol=1e-10, atol=1e-12)


def test_mish_without_gradient_and_in_float32():
    x = torch.cat([torch.linspace(-100, 100, 2001), torch.randn(1000) * 3])
    # float32: t = (1 - s^2) / (1 + s^2) loses its digits to cancellation where mish(x) ~ x e^x is
    # below ~1e-6 in size (x < -15), hence the absolute tolerance
    with torch.no_grad():
        torch.testing.assert_close(lean_mish(x), F.mish(x), rtol=1e-5, atol=1e-5)
    x64 = x.double().requires_grad_()
    ref, = torch.autograd.grad(F.mish(x64).sum(), x64)
    x32 = x.clone().requires_grad_()
    out, = torch.autograd.grad(lean_mish(x32).sum(), x32)
    torch.testing.assert_close(out.double(), ref, rtol=1e-5, atol=1e-5)


def _unet_prior_with_mish(monkeypatch, mish, seed=0):
    import torchrl_lpt.modules.prior as prior_module

    monkeypatch.setattr(prior_module, "mish", mish)
    torch.manual_seed(seed)
    prior = make_prior((2, 12), dim=4, dim_mults=(1, 2, 4)).double()
    with torch.no_grad():  # the last conv is zero-initialised: make the UNet's own gradient non-zero
        prior.module.out.weight.normal_(0, 0.5)
        prior.module.out.bias.normal_()
        for m in prior.module.modules():
            if isinstance(m, torch.nn.GroupNorm):
                m.weight.normal_(1, 0.3)
                m.bias.normal_(0, 0.3)
    return prior


def test_unet_planning_gradient_equals_aten_mish_reference(monkeypatch):
    """The planning target's value and z0-gradient (frozen parameters) through the UNet prior, and the
    parameter gradients of a training pass, equal the same model built on ``F.mish``."""
    from torchrl_lpt.langevin import frozen_parameters, plan_log_prob

    torch.manual_seed(1)
    head = make_return_head((2, 12)).double()
    z0, y = torch.randn(5, 2, 12, dtype=torch.float64) * 2, torch.randn(5, dtype=torch.float64)
    results = []
    for mish in (lean_mish, F.mish):
        prior = _unet_prior_with_mish(monkeypatch, mish)
        target = plan_log_prob(prior, head.module, y, guidance_weight=3.0)
        with frozen_parameters(prior, head):
            z = z0.clone().requires_grad_()
            lp = target(z)
            g, = torch.autograd.grad(lp.sum(), z)
        zz = prior(TensorDict({"z0": z0}, [5]))["z"]
        params = list(prior.parameters())
        pg = torch.autograd.grad((zz * torch.linspace(-1, 1, zz.numel(), dtype=zz.dtype).view_as(zz)).sum(), params)
        with torch.no_grad():
            z_nograd = prior(TensorDict({"z0": z0}, [5]))["z"]
        results.append((lp.detach(), g, zz.detach(), z_nograd, pg))
    (lp1, g1, z1, zn1, pg1), (lp2, g2, z2, zn2, pg2) = results
    assert g2.abs().max() > 1e-3  # the reference gradient is not trivially zero
    torch.testing.assert_close(lp1, lp2, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(g1, g2, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(z1, z2, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(zn1, z2, rtol=1e-12, atol=1e-12)
    for a, b in zip(pg1, pg2):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def test_bf16_autocast_runs_through_the_blocked_kernel():
    g = _gen(K=8).float()
    obs, act, z = torch.randn(2, 40, 3), torch.randn(2, 40, 2), torch.randn(2, 2, 4)
    with torch.no_grad():
        ref = g(obs, act, z)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = g(obs, act, z)
    torch.testing.assert_close(low.float(), ref, rtol=0.05, atol=0.05)


def test_bool_mask_dropout_equals_torch_dropout_bit_for_bit():
    """The CPU training dropout keeps a bool mask for the backward; values, gradients and the RNG stream are
    those of ``F.dropout``, and in eval mode it is the identity without the module call."""
    import torchrl_lpt.modules.fastpaths as fastpaths
    from torchrl_lpt.modules.fastpaths import MaskDropout

    drop = MaskDropout(0.1).train()
    x = torch.randn(4, 30, 16, requires_grad=True)
    g = torch.randn(4, 30, 16)
    torch.manual_seed(3)
    a = F.dropout(x, 0.1, training=True)
    (ga,) = torch.autograd.grad(a, x, g)
    after_a = torch.rand(3)
    torch.manual_seed(3)
    b = drop(x)
    (gb,) = torch.autograd.grad(b, x, g)
    assert torch.equal(a, b) and torch.equal(ga, gb) and torch.equal(torch.rand(3), after_a)
    # a whole generator trained one step: the same loss and gradients with F.dropout's own module
    gen = TrajectoryGenerator(3, 2, latent_shape=(2, 4), context_length=6, hidden=16, n_layers=2, dropout=0.3).train()
    obs, act, z = torch.randn(2, 9, 3), torch.randn(2, 9, 2), torch.randn(2, 2, 4)
    torch.manual_seed(5)
    lp = gen.log_prob(obs, act, z).sum()
    grads = torch.autograd.grad(lp, list(gen.parameters()))
    plain = fastpaths._MaskDropoutFn.apply
    try:
        fastpaths._MaskDropoutFn.apply = lambda t, p: F.dropout(t, p, training=True)
        torch.manual_seed(5)
        lp_ref = gen.log_prob(obs, act, z).sum()
        grads_ref = torch.autograd.grad(lp_ref, list(gen.parameters()))
    finally:
        fastpaths._MaskDropoutFn.apply = plain
    assert torch.equal(lp, lp_ref) and all(torch.equal(u, v) for u, v in zip(grads, grads_ref))
    drop.eval()
    assert drop(x) is x


def test_eval_mode_switches_only_modules_in_train_mode():
    """The actor's per-step eval_mode: a module all in eval mode is not touched (no train()/eval() walk); one
    with a submodule in train mode is put in eval mode for the block and back in its own mode after."""
    from torchrl_lpt.langevin import eval_mode, in_training

    calls = []

    class Probe(torch.nn.Module):
        def train(self, mode=True):
            calls.append(mode)
            return super().train(mode)

    quiet, mixed = Probe().eval(), torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.Dropout(0.5)).eval()
    mixed[1].train()
    calls.clear()
    assert not in_training(quiet) and in_training(mixed)
    with eval_mode(quiet, mixed):
        assert not in_training(mixed)
    assert calls == [] and not mixed.training  # restored to the top module's mode, as before


def test_kv_cache_reuse_advances_in_place_and_equals_a_copy_per_step():
    """step(..., reuse=True) writes the new tokens after the cache it returned last (one copy every RING_STEPS
    steps): the same predictions and caches as the copy per step, over more than one buffer, and a cache
    returned earlier keeps its values (passing it back takes the copy)."""
    from torchrl_lpt.modules.cache import RING_STEPS

    g = _gen(None, K=6, n_layers=2)
    ring, plain = TrajectoryKVCache(g), TrajectoryKVCache(g)
    N, steps = 3, 2 * RING_STEPS + 5
    obs, act = torch.randn(steps, N, 3, dtype=torch.float64), torch.randn(steps, N, 2, dtype=torch.float64)
    zkv = ring.latent_kv(torch.randn(N, 2, 4, dtype=torch.float64))
    a = b = torch.zeros(N, *ring.state_shape(), dtype=torch.float64)
    kept = None
    with torch.no_grad():
        for t in range(steps):
            step = torch.full((N,), t)
            pa, a = ring.step(obs[t], act[t - 1], step, a, zkv, reuse=True)
            pb, b = plain.step(obs[t], act[t - 1], step, b, zkv)
            assert torch.equal(pa, pb) and torch.equal(a, b)
            if t == 10:
                kept, kept_value = a, a.clone()
        assert torch.equal(kept, kept_value)
        again, _ = ring.step(obs[11], act[10], torch.full((N,), 11), kept, zkv, reuse=True)  # an old cache
        assert torch.equal(kept, kept_value) and torch.equal(a, b)
