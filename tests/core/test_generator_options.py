"""Generator options that decide how much the plan z matters: action_std, latent_init, action_token_dropout."""
import math

import pytest
import torch

from torchrl_lpt.config import LPTConfig
from torchrl_lpt.modules import TrajectoryGenerator

LATENT = (2, 8)


def gen(**kw):
    kw = {"latent_shape": LATENT, "context_length": 3, "hidden": 32, "n_layers": 2, "n_heads": 2, "max_timestep": 16,
          "dropout": 0.0, **kw}
    return TrajectoryGenerator(3, 2, **kw)


def test_action_std_is_the_gaussian_std():
    torch.manual_seed(0)
    g1, g2 = gen(), gen(action_std=0.5)
    g2.load_state_dict(g1.state_dict())
    obs, act, z = torch.randn(4, 6, 3), torch.randn(4, 6, 2), torch.randn(4, *LATENT)
    with torch.no_grad():
        mu = g1(obs, act, z)
        lp = g2.log_prob(obs, act, z)
    # log N(a; mu, 0.25 I) up to the constant -d log(0.5) - d/2 log(2 pi), written out
    expected = torch.distributions.Normal(mu, 0.5).log_prob(act).sum((-1, -2)) - 6 * 2 * (
        -math.log(0.5) - 0.5 * math.log(2 * math.pi))
    torch.testing.assert_close(lp, expected)


def test_default_latent_init_lets_z_move_the_actions_from_the_start():
    obs, act = torch.randn(8, 6, 3), torch.randn(8, 6, 2)
    za, zb = torch.randn(8, *LATENT), torch.randn(8, *LATENT)
    effect = {}
    for init in ("gpt", "default"):
        torch.manual_seed(0)
        g = gen(latent_init=init).eval()
        with torch.no_grad():
            effect[init] = (g(obs, act, za) - g(obs, act, zb)).abs().mean()
    # N(0, 0.02) weights on three layers of the z path: z barely reaches the output at init
    assert effect["default"] > 20 * effect["gpt"], effect


def test_action_token_dropout_hides_actions_in_training_only():
    torch.manual_seed(0)
    g, g0 = gen(action_token_dropout=0.5), gen()
    g0.load_state_dict(g.state_dict())
    obs, act, z = torch.randn(4, 6, 3), torch.randn(4, 6, 2), torch.randn(4, *LATENT)
    g.eval(), g0.eval()
    torch.testing.assert_close(g(obs, act, z), g0(obs, act, z))  # eval: the paper's model
    g.train()
    a, b = g(obs, act, z), g(obs, act, z)
    assert not torch.allclose(a, b)  # a fresh draw of hidden actions per forward
    # hidden actions carry no information: with all but the current step's action replaced,
    # the training output no longer depends on the actions' values
    g_all = gen(action_token_dropout=0.999999)
    g_all.load_state_dict(g.state_dict())
    g_all.train()
    torch.testing.assert_close(g_all(obs, act, z), g_all(obs, torch.randn_like(act), z))


@pytest.mark.parametrize("kw, match", [({"action_std": 0.0}, "action_std"), ({"latent_init": "xavier"}, "latent_init"),
                                        ({"action_token_dropout": 1.0}, "action_token_dropout")])
def test_bad_options_are_named(kw, match):
    with pytest.raises(ValueError, match=match):
        gen(**kw)
    # action_token_dropout is a module option kept for study, no longer a config field
    with pytest.raises(TypeError if "action_token_dropout" in kw else ValueError, match=match):
        LPTConfig(**kw)
