"""LPTLoss as TorchRL's losses compose: output selection keeps the chain, dtypes are checked, the functional API."""
import pytest
import torch
from tensordict import TensorDict

from _two_mode import two_mode_dataset
from torchrl_lpt import LPTLoss
from torchrl_lpt.modules import make_prior, make_return_head, make_trajectory_generator

LATENT = (2, 4)


def _loss():
    torch.manual_seed(0)
    gen = make_trajectory_generator(2, 1, latent_shape=LATENT, context_length=2, hidden=8, n_layers=1, max_timestep=8,
                                    dropout=0.0)
    return LPTLoss(make_prior(LATENT, "mlp"), gen, make_return_head(LATENT, hidden=8), langevin_steps=2)


def test_selecting_the_loss_terms_keeps_z0_for_the_chain_write_back():
    loss = _loss().select_out_keys("loss_action", "loss_return")
    rb = two_mode_dataset(8).replay_buffer(4, latent_shape=LATENT)
    sample = rb.sample()
    out = loss(sample)
    assert {"loss_action", "loss_return", "z0"} <= set(out.keys()) and "energy_before" not in out.keys()
    loss.write_back_chains(rb, sample, out)
    assert rb.storage[sample["index"]]["z0_chain_valid"].all()
    torch.testing.assert_close(rb.storage[sample["index"]]["z0_chain"], out["z0"])


def test_a_batch_in_another_dtype_than_the_modules_is_named():
    loss = _loss().double()
    batch = two_mode_dataset(4).replay_buffer(4, latent_shape=LATENT).sample()
    with pytest.raises(TypeError, match=r"'observation' is torch.float32 but the modules are torch.float64"):
        loss(batch)
    out = loss(batch.apply(lambda t: t.double() if t.is_floating_point() else t))
    assert out["loss_action"].dtype == torch.float64


def test_the_functional_api_swaps_every_parameter():
    loss = _loss()
    assert loss.functional is False and loss.get_stateful_net("prior") is loss.prior
    batch = two_mode_dataset(4).replay_buffer(4, latent_shape=LATENT).sample()
    params = TensorDict.from_module(loss)
    zeros = params.apply(torch.zeros_like)
    with zeros.to_module(loss):  # every weight at 0: the generator predicts tanh(0) = 0 for every action
        torch.manual_seed(1)
        out0 = loss(batch)
    torch.manual_seed(1)
    out1 = loss(batch)
    assert not torch.equal(out0["loss_action"], out1["loss_action"])
    restored = TensorDict.from_module(loss)
    assert all(torch.equal(restored.get(k), params.get(k)) for k in params.keys(True, True))  # swapped back
    assert any(params.get(k).abs().sum() > 0 for k in params.keys(True, True))


@pytest.mark.parametrize("warm", [[True, False, True], [True, True, True]])
def test_the_compiled_sampler_runs_the_longest_loop_to_the_same_z0(monkeypatch, warm):
    """Under torch.compile the loop length does not depend on the chains (no host sync); the chains that
    need fewer steps are masked, so z0 and the loss terms are the eager ones (here with N=3 from noise,
    1 from a chain, noise off: the same numbers whatever the RNG)."""
    loss = _loss()
    loss.langevin_steps, loss.langevin_steps_persistent, loss.langevin_noise = 3, 1, False
    B = len(warm)
    td = TensorDict({"observation": torch.randn(B, 4, 2), "action": torch.rand(B, 4, 1), "return": torch.randn(B),
                     "z0_chain": torch.randn(B, *LATENT), "z0_chain_valid": torch.tensor(warm)}, [B])
    torch.manual_seed(1)  # the fresh chains' starting noise
    eager = loss(td)
    monkeypatch.setattr("torchrl_lpt.objectives._compiling", lambda: True)  # the path a compiled call traces
    torch.manual_seed(1)
    compiled = loss(td)
    for key in ("z0", "loss_action", "loss_return"):
        torch.testing.assert_close(compiled[key], eager[key], rtol=0, atol=0, msg=key)
