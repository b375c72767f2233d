"""replay_buffer(keys=...): the rows under a remapped loss's keys, chain columns and cropping included."""
import pytest
import torch

from _two_mode import two_mode_dataset
from torchrl_lpt import LPTLoss
from torchrl_lpt.modules import make_prior, make_return_head, make_trajectory_generator

OBS, ACT, VALID = ("agent", "obs"), ("agent", "act"), ("agent", "valid")
LATENT = (2, 4)


def _loss():
    gen = make_trajectory_generator(2, 1, in_keys=[OBS, ACT, "z"], latent_shape=LATENT, context_length=2, hidden=8,
                                    n_layers=1, max_timestep=8)
    loss = LPTLoss(make_prior(LATENT, "mlp"), gen, make_return_head(LATENT, hidden=8), langevin_steps=2)
    loss.set_keys(observation=OBS, action=ACT, mask=VALID, return_="y", chain=("lpt", "chain"),
                  chain_valid=("lpt", "chain_valid"))
    return loss


def test_the_rows_sit_under_the_losss_keys_and_train_with_it():
    data = two_mode_dataset(8, horizon=5)
    data.data["mask"][:, 3:] = False  # 3 steps of 5: the batch is cropped on the renamed step keys too
    data.data["length"][:] = 3
    loss = _loss()
    rb = data.replay_buffer(8, latent_shape=LATENT, keys=loss)
    sample = rb.sample()
    keys = set(sample.keys(True, True))
    assert {OBS, ACT, VALID, "y", ("lpt", "chain"), ("lpt", "chain_valid"), "length", "traj_index"} <= keys
    assert not {"observation", "action", "mask", "return", "z0_chain", "z0_chain_valid"} & keys
    torch.testing.assert_close(sample["y"], data.returns[sample["index"]])
    assert sample[OBS].shape[1] == sample[ACT].shape[1] == sample[VALID].shape[1] == 3
    out = loss(sample)
    (out["loss_action"] + out["loss_return"]).backward()
    loss.write_back_chains(rb, sample, out)
    assert rb.storage[sample["index"]]["lpt", "chain_valid"].all()
    assert "observation" in data.data.keys()  # the dataset keeps its own names


def test_keys_as_a_dict_or_tensor_keys_and_unknown_names():
    data = two_mode_dataset(4)
    loss = _loss()
    a = data.replay_buffer(4, latent_shape=LATENT, keys=loss.tensor_keys).sample()
    b = data.replay_buffer(4, latent_shape=LATENT, keys={"observation": OBS, "action": ACT, "mask": VALID,
                                                         "return_": "y", "chain": ("lpt", "chain"),
                                                         "chain_valid": ("lpt", "chain_valid")}).sample()
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    with pytest.raises(ValueError, match=r"unknown key names \['obs'\]"):
        data.replay_buffer(4, keys={"obs": OBS})
