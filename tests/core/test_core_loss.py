"""LPTLoss: padding invariance, key remapping, persistent chains, bad input."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_lpt import LPTLoss, write_back_chains
from torchrl_lpt.modules import make_prior, make_return_head, make_trajectory_generator

LATENT = (2, 8)


def make_loss(**kw):
    gen = make_trajectory_generator(3, 2, latent_shape=LATENT, context_length=3, hidden=16, n_layers=2, n_heads=2,
                                    max_timestep=32, dropout=0.0)
    return LPTLoss(make_prior(LATENT, dim=4, dim_mults=(1, 2)), gen, make_return_head(LATENT, hidden=16), **kw)


def batch(B=3, T=7):
    return TensorDict({"observation": torch.randn(B, T, 3), "action": torch.randn(B, T, 2), "return": torch.randn(B),
                       "mask": torch.ones(B, T, dtype=torch.bool), "traj_index": torch.arange(B)}, [B])


def pad(td, T_new, lengths):
    """Right-pad to T_new and invalidate steps past each length, with garbage in the padding."""
    B, T = td.batch_size[0], td["observation"].shape[1]
    out = td.clone()
    out["observation"] = torch.cat([td["observation"], 1e3 * torch.randn(B, T_new - T, 3)], 1)
    out["action"] = torch.cat([td["action"], 1e3 * torch.randn(B, T_new - T, 2)], 1)
    steps = torch.arange(T_new)[None]
    out["mask"] = steps < torch.as_tensor(lengths)[:, None]
    garbage = ~out["mask"]
    out["observation"][garbage] = 77.0
    out["action"][garbage] = -55.0
    return out


def loss_and_grads(loss, td):
    out = loss(td)
    total = out["loss_action"] * td["mask"].sum() + out["loss_return"]  # undo the per-step mean
    loss.zero_grad()
    total.backward()
    return out, {n: p.grad.clone() for n, p in loss.named_parameters() if p.grad is not None}


@pytest.mark.parametrize("bucket_by_length", [False, True])
def test_padding_changes_no_loss_and_no_gradient(bucket_by_length):
    loss = make_loss(langevin_noise=False, langevin_steps_persistent=3, bucket_by_length=bucket_by_length)
    td = batch(T=7)
    lengths = torch.tensor([7, 4, 2])
    td["z0_chain"] = torch.randn(3, *LATENT)
    td["z0_chain_valid"] = torch.ones(3, dtype=torch.bool)
    short, long = pad(td, 7, lengths), pad(td, 12, lengths)
    out1, g1 = loss_and_grads(loss, short)
    out2, g2 = loss_and_grads(loss, long)
    torch.testing.assert_close(out1["z0"], out2["z0"])
    torch.testing.assert_close(out1["loss_action"], out2["loss_action"])
    torch.testing.assert_close(out1["loss_return"], out2["loss_return"])
    assert g1.keys() == g2.keys() and len(g1) > 10
    for name in g1:
        torch.testing.assert_close(g1[name], g2[name], msg=name)


def test_output_terms_and_z0():
    loss = make_loss()
    out = loss(batch())
    assert set(out.keys()) >= {"loss_action", "loss_return", "energy_before", "energy_after", "return_error", "z0"}
    assert out["z0"].shape == (3, *LATENT) and not out["z0"].requires_grad
    for key in ("energy_before", "energy_after", "return_error"):
        assert not out[key].requires_grad
    assert out["loss_action"].requires_grad and out["loss_return"].requires_grad
    (out["loss_action"] + out["loss_return"]).backward()
    assert all(p.grad is not None for p in loss.prior.parameters())


def test_a_selection_without_energy_after_skips_its_forward_and_changes_nothing_else():
    torch.manual_seed(0)
    full, lean = make_loss(), make_loss()
    lean.load_state_dict(full.state_dict())
    lean.select_out_keys("loss_action", "loss_return", "energy_before", "return_error")
    calls = {}
    for name, loss in (("full", full), ("lean", lean)):
        calls[name] = 0

        def count(*_, name=name):
            calls[name] += 1

        loss.prior.register_forward_hook(count)
    td = batch()
    outs, grads = {}, {}
    for name, loss in (("full", full), ("lean", lean)):
        torch.manual_seed(1)  # the same Langevin noise
        outs[name] = out = loss(td.clone())
        (out["loss_action"] + out["loss_return"]).backward()
        grads[name] = {k: p.grad.clone() for k, p in loss.named_parameters() if p.grad is not None}
    assert "energy_after" in outs["full"].keys() and "energy_after" not in outs["lean"].keys()
    # N Langevin evaluations + the MLE pass; the full loss evaluates the prior once more at the result
    assert calls["full"] == calls["lean"] + 1 == full.langevin_steps + 2
    for key in ("z0", "loss_action", "loss_return", "energy_before", "return_error"):
        assert torch.equal(outs["full"][key], outs["lean"][key]), key
    assert grads["full"].keys() == grads["lean"].keys()
    for k in grads["full"]:
        assert torch.equal(grads["full"][k], grads["lean"][k]), k
    assert "z0" in lean.out_keys  # the chains' key stays in any selection


def test_rows_grouped_by_length_give_what_each_trajectory_gives_alone():
    """bucket_by_length: the batch runs in groups of rows cut to their longest; z0, the energies, the losses and
    the gradients are the whole padded batch's, and each row's z0 and energy are what that trajectory gives
    alone, unpadded (an independent reference: no batch, no padding, no grouping)."""
    torch.manual_seed(0)
    loss = make_loss(langevin_noise=False, langevin_steps_persistent=3, bucket_by_length=False)
    lengths = [700, 3, 30, 10, 650, 20]
    B, T = len(lengths), max(lengths)
    td = pad(batch(B=B, T=T), T, lengths)
    td["z0_chain"] = torch.randn(B, *LATENT)
    td["z0_chain_valid"] = torch.ones(B, dtype=torch.bool)
    whole, g_whole = loss_and_grads(loss, td.clone())
    seen = []
    hook = loss.trajectory_generator.module.register_forward_pre_hook(lambda m, args: seen.append(args[0].shape[:2]))
    loss.bucket_by_length = True
    grouped, g_grouped = loss_and_grads(loss, td.clone())
    hook.remove()
    # the MLE forward: the two longest rows (700, 650) in one call, the four others cut to 30 steps
    assert sorted(tuple(s) for s in seen) == [(2, 700), (4, 30)], seen
    for key in ("z0", "energy_before", "energy_after", "loss_action", "loss_return", "return_error"):
        torch.testing.assert_close(grouped[key], whole[key], rtol=1e-5, atol=1e-5, msg=key)
    assert g_whole.keys() == g_grouped.keys() and len(g_whole) > 10
    for name in g_whole:
        torch.testing.assert_close(g_grouped[name], g_whole[name], rtol=1e-4, atol=1e-6, msg=name)
    loss.reduction = "none"
    per_row = loss(td.clone())
    for i, n in enumerate(lengths):
        alone = loss(td[i:i + 1].clone().apply(lambda x: x[:, :n] if x.ndim >= 2 and x.shape[1] == T else x))
        torch.testing.assert_close(per_row["z0"][i], alone["z0"][0], rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(per_row["energy_before"][i], alone["energy_before"][0], rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="bucket_by_length"):
        make_loss(bucket_by_length="yes")


def test_length_groups_trade_padding_for_calls():
    from torchrl_lpt.objectives import length_groups

    assert length_groups([5] * 16, 64) == [(list(range(16)), 5)]  # equal lengths: one group
    assert length_groups([100] * 15 + [1000], 64) == [([15], 1000), (list(range(15)), 100)]
    assert length_groups([3, 1, 2], 0) == [([0], 3), ([2], 2), ([1], 1)]  # free calls: no padding at all
    assert length_groups([3, 1, 2], 1e9) == [([0, 2, 1], 3)]  # costly calls: one group
    lengths = list(torch.randint(1, 1000, (300,)).tolist())
    groups = length_groups(lengths, 64)
    assert sorted(r for rows, _ in groups for r in rows) == list(range(300)) and len(groups) <= 64
    assert all(length == max(lengths[r] for r in rows) for rows, length in groups)


def test_langevin_in_chunks_and_recomputed_blocks_change_nothing_but_memory():
    """The sampler over row chunks (each trajectory's posterior reads its own row) and the generator's
    activation checkpointing (dropout replayed) give the same z0, losses and gradients as the plain loss."""
    LAT = LATENT

    def build(**gen_kw):
        torch.manual_seed(0)
        gen = make_trajectory_generator(3, 2, latent_shape=LAT, context_length=3, hidden=16, n_layers=2, n_heads=2,
                                        max_timestep=32, dropout=0.2, **gen_kw)
        return gen, make_prior(LAT, dim=4, dim_mults=(1, 2)), make_return_head(LAT, hidden=16)

    gen, prior, head = build()
    plain = LPTLoss(prior, gen, head)
    gen, prior, head = build(activation_checkpoint=True)
    lean = LPTLoss(prior, gen, head, langevin_chunk=2)
    td = batch(B=5)  # chunks of 2, 2 and 1
    results = {}
    for name, loss in (("plain", plain), ("lean", lean)):
        loss.train()
        torch.manual_seed(3)
        out = loss(td.clone())
        (out["loss_action"] + out["loss_return"]).backward()
        results[name] = out, {k: p.grad for k, p in loss.named_parameters() if p.grad is not None}
    (a, ga), (b, gb) = results["plain"], results["lean"]
    for key in ("z0", "loss_action", "loss_return", "energy_before", "energy_after"):
        torch.testing.assert_close(a[key], b[key], rtol=1e-6, atol=1e-6, msg=key)
    assert ga.keys() == gb.keys()
    for k in ga:
        torch.testing.assert_close(ga[k], gb[k], rtol=1e-6, atol=1e-7, msg=k)
    # what autograd keeps of a training forward of the generator: the blocks' activations only without
    saved = {}
    for name, loss in (("plain", plain), ("lean", lean)):
        sizes = []
        with torch.autograd.graph.saved_tensors_hooks(lambda t: sizes.append(t.numel()) or t, lambda t: t):
            loss.trajectory_generator.module(td["observation"], td["action"], torch.randn(5, *LAT))
        saved[name] = sum(sizes)
    assert saved["lean"] < saved["plain"] / 2, saved
    with pytest.raises(ValueError, match="langevin_chunk"):
        LPTLoss(prior, gen, head, langevin_chunk=0)


def test_langevin_lowers_the_energy():
    loss = make_loss(langevin_noise=False, langevin_steps=30, langevin_step_size=0.05)
    out = loss(batch())
    assert out["energy_after"] < out["energy_before"]


def test_set_keys_remaps_every_input():
    loss = make_loss(langevin_noise=False)
    td = batch()
    td["z0_chain"] = torch.randn(3, *LATENT)
    ref = loss(td)
    renamed = TensorDict({("data", "obs"): td["observation"], "act": td["action"], "ret": td["return"],
                          "valid": td["mask"], "chain": td["z0_chain"]}, [3])
    loss.set_keys(observation=("data", "obs"), action="act", return_="ret", mask="valid", chain="chain", z0="z0_new")
    out = loss(renamed)
    torch.testing.assert_close(out["z0_new"], ref["z0"])
    torch.testing.assert_close(out["loss_action"], ref["loss_action"])
    with pytest.raises(ValueError, match="not an accepted"):
        loss.set_keys(obsrvation="x")


def test_persistent_chain_warm_start_and_noise_start():
    loss = make_loss(langevin_noise=False, langevin_steps=5, langevin_steps_persistent=0)
    td = batch()
    td["z0_chain"] = torch.randn(3, *LATENT)
    td["z0_chain_valid"] = torch.tensor([True, False, True])
    out = loss(td)
    # valid chains with 0 persistent steps come back untouched; the invalid one started from noise
    assert torch.equal(out["z0"][[0, 2]], td["z0_chain"][[0, 2]])
    assert not torch.allclose(out["z0"][1], td["z0_chain"][1])


def test_write_back_changes_exactly_the_sampled_rows():
    n = 10
    data = TensorDict({"observation": torch.randn(n, 7, 3), "action": torch.randn(n, 7, 2), "return": torch.randn(n),
                       "mask": torch.ones(n, 7, dtype=torch.bool), "traj_index": torch.arange(n),
                       "z0_chain": torch.zeros(n, *LATENT), "z0_chain_valid": torch.zeros(n, dtype=torch.bool)}, [n])
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(n), batch_size=4)
    rb.extend(data)
    before = rb.storage[torch.arange(n)].clone()
    sample = rb.sample()
    out = make_loss()(sample)
    write_back_chains(rb, sample, out)
    after = rb.storage[torch.arange(n)]
    rows = torch.zeros(n, dtype=torch.bool)
    rows[sample["index"]] = True
    assert after["z0_chain_valid"].equal(rows)
    assert torch.equal(after["z0_chain"][~rows], before["z0_chain"][~rows])
    # the stored chain of each sampled trajectory is the z0 the loss sampled for it
    for i, idx in enumerate(sample["index"].tolist()):
        if (sample["index"] == idx).sum() == 1:
            assert torch.equal(after["z0_chain"][idx], out["z0"][i])
    for key in ("observation", "action", "return"):
        assert torch.equal(after[key], before[key])


def test_write_back_needs_chain_columns():
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(4), batch_size=2)
    rb.extend(batch(B=4))
    sample = rb.sample()
    with pytest.raises(KeyError, match="z0_chain"):
        write_back_chains(rb, sample, torch.zeros(2, *LATENT))


@pytest.mark.parametrize(
    "mutate,exc,match",
    [
        (lambda td: td.exclude("return"), KeyError, "return"),
        (lambda td: td.set("observation", torch.randn(3, 7, 5)), ValueError, "observation"),
        (lambda td: td.set("action", torch.randn(3, 7, 4)), ValueError, "action"),
        (lambda td: td.set("return", torch.tensor([0.0, float("nan"), 1.0])), ValueError, "NaN"),
        (lambda td: td.set("return", torch.randn(3, 7)), ValueError, "return"),
        (lambda td: td.set("mask", torch.ones(3, 6, dtype=torch.bool)), ValueError, "mask"),
        (lambda td: td.set("z0_chain", torch.randn(3, 5)), ValueError, "z0_chain"),
        # the contract is right padding: left padding or an empty row is refused, naming the row
        (lambda td: td.set("mask", torch.arange(7).expand(3, 7) >= torch.tensor([[0], [3], [0]])), ValueError,
         r"rows \[1\] are not right-padded \(row 1: step 0 is padding"),
        (lambda td: td.set("mask", torch.arange(7).expand(3, 7) < torch.tensor([[7], [5], [0]])), ValueError,
         r"rows \[2\] have no valid step"),
    ],
)
def test_bad_input_is_a_clear_error(mutate, exc, match):
    with pytest.raises(exc, match=match):
        make_loss()(mutate(batch()))


def test_inference_mode_says_the_posterior_needs_gradients():
    loss, td = make_loss(), batch()
    with torch.inference_mode(), pytest.raises(RuntimeError, match="under torch.inference_mode.*needs gradients"):
        loss(td)
    with torch.inference_mode():
        frozen = batch()
    with pytest.raises(RuntimeError, match="tensors made under torch.inference_mode"):
        loss(frozen)
    with torch.no_grad():  # the sampler enables gradients for z0 itself
        assert torch.isfinite(loss(td)["loss_action"])


def test_generator_without_log_prob_is_rejected():
    from tensordict.nn import TensorDictModule
    bad = TensorDictModule(torch.nn.Linear(3, 2), in_keys=["observation"], out_keys=["action_pred"])
    with pytest.raises(TypeError, match="log_prob"):
        LPTLoss(make_prior(LATENT), bad, make_return_head(LATENT))
