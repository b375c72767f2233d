"""LPT learns: with two behaviour modes whose returns differ, the target return selects the mode."""
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_lpt import LPTLoss, infer_plan, write_back_chains
from torchrl_lpt.modules import make_prior, make_return_head, make_trajectory_generator


def two_mode_dataset(n=64, T=8):
    """Mode A pushes +0.8 and earns y=1; mode B pushes -0.8 and earns y=0. States carry no hint of the mode."""
    mode_a = torch.arange(n) % 2 == 0
    sign = torch.where(mode_a, 1.0, -1.0)
    action = (0.8 * sign[:, None, None] + 0.1 * torch.randn(n, T, 1)).clamp(-1, 1)
    return TensorDict({
        "observation": torch.randn(n, T, 2),
        "action": action,
        "return": mode_a.float() + 0.05 * torch.randn(n),
        "mask": torch.ones(n, T, dtype=torch.bool),
        "traj_index": torch.arange(n),
        "z0_chain": torch.zeros(n, 2, 8),
        "z0_chain_valid": torch.zeros(n, dtype=torch.bool),
    }, [n])


def fit(loss, data, *, steps: int, lr: float = 3e-3, batch_size: int = 32):
    """Algorithm 1 on ``data`` (Adam, persistent chains); returns the last loss output, ``loss`` in eval mode."""
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(len(data)), batch_size=batch_size)
    rb.extend(data)
    opt = torch.optim.Adam(loss.parameters(), lr=lr)
    for _ in range(steps):
        sample = rb.sample()
        out = loss(sample)
        opt.zero_grad()
        (out["loss_action"] + out["loss_return"]).backward()
        opt.step()
        write_back_chains(rb, sample, out)
    loss.eval()
    return out


def test_planning_with_high_or_low_return_picks_that_mode():
    latent = (2, 8)
    prior = make_prior(latent, dim=8, dim_mults=(1, 2))
    gen = make_trajectory_generator(2, 1, latent_shape=latent, context_length=2, hidden=32, n_layers=1, n_heads=2,
                                    max_timestep=8, dropout=0.0, action_low=-1.0, action_high=1.0)
    head = make_return_head(latent, hidden=32, return_loc=0.5, return_scale=0.5, sigma=0.5)
    loss = LPTLoss(prior, gen, head, langevin_steps=15, langevin_steps_persistent=3, langevin_step_size=0.1)
    out = fit(loss, two_mode_dataset(), steps=250)

    obs = torch.randn(32, 8, 2)
    actions = {}
    for y in (1.0, 0.0):
        z0 = infer_plan(prior, head.module, torch.full((32,), y), latent, n_steps=100, step_size=0.05)
        z = prior(TensorDict(z0=z0, batch_size=[32]))["z"]
        # act step by step as an agent would: predictions at t only use actions taken before t
        act = torch.zeros(32, 8, 1)
        with torch.no_grad():
            for t in range(8):
                act[:, t] = gen.module(obs[:, : t + 1], act[:, : t + 1], z)[:, t]
        actions[y] = act
    assert actions[1.0].mean() > 0.4, actions[1.0].mean()
    assert actions[0.0].mean() < -0.4, actions[0.0].mean()
    # and the return head agrees with the plans it produced
    assert out["return_error"] < 0.3
