"""LPTActor: per-env re-planning, exact agreement with training-time predictions, TorchRL rollouts."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, DoubleToFloat, GymEnv, InitTracker, SerialEnv, TransformedEnv

from torchrl_lpt.actor import LPTActor
from torchrl_lpt.modules import make_prior, make_return_head, make_trajectory_generator
from torchrl_lpt.planning import PlanBank, PlanStart

LATENT = (2, 8)


def make_actor(K=4, **kw):
    gen = make_trajectory_generator(3, 1, latent_shape=LATENT, context_length=K, hidden=16, n_layers=2, n_heads=2,
                                    max_timestep=64, action_low=-2.0, action_high=2.0)
    kw.setdefault("langevin_steps", 5)
    return LPTActor(make_prior(LATENT), gen, make_return_head(LATENT), target_return=1.0, **kw).eval()


def pendulum_envs(n, actor):
    make = lambda: TransformedEnv(GymEnv("Pendulum-v1"), Compose(InitTracker(), DoubleToFloat()))  # noqa: E731
    return TransformedEnv(SerialEnv(n, make), actor.make_tensordict_primer())


def test_replans_exactly_the_envs_that_reset():
    actor = make_actor()
    N = 3
    td = TensorDict({"observation": torch.randn(N, 3), "is_init": torch.tensor([[True], [False], [True]]),
                     "lpt_z0": torch.full((N, *LATENT), 5.0), "lpt_z": torch.full((N, *LATENT), 5.0),
                     "lpt_obs": torch.ones(N, 3, 3), "lpt_action": torch.ones(N, 3, 1),
                     "lpt_step": torch.full((N, 1), 7)}, [N])
    out = actor(td.clone())
    nxt = out["next"]
    assert torch.equal(nxt["lpt_z"][1], td["lpt_z"][1])  # kept its plan
    assert not torch.allclose(nxt["lpt_z"][0], td["lpt_z"][0]) and not torch.allclose(nxt["lpt_z"][2], td["lpt_z"][2])
    assert nxt["lpt_step"].flatten().tolist() == [1, 8, 1]
    # the reset envs' context is cleared: only the current observation enters the window
    assert torch.equal(nxt["lpt_obs"][0, :-1], torch.zeros(2, 3))
    assert torch.equal(nxt["lpt_obs"][0, -1], td["observation"][0])
    assert torch.equal(nxt["lpt_obs"][1, :-1], td["lpt_obs"][1, 1:])


def test_actions_equal_the_generator_on_the_whole_trajectory():
    actor = make_actor(K=4)
    env = pendulum_envs(2, actor)
    roll = env.rollout(15, actor, break_when_any_done=False)
    plans = roll["next", "lpt_z"]  # the plan each step acted on
    z = plans[:, 0]
    assert torch.equal(plans, z[:, None].expand_as(plans))  # planned once per episode
    with torch.no_grad():
        full = actor.generator(roll["observation"], roll["action"], z)  # [2, 15, 1], training-time forward
    torch.testing.assert_close(roll["action"], full, rtol=1e-5, atol=1e-6)


def test_state_dict_round_trip_gives_identical_actions(tmp_path):
    actor = make_actor()
    torch.save(actor.state_dict(), tmp_path / "actor.pt")
    other = make_actor()
    other.load_state_dict(torch.load(tmp_path / "actor.pt"))
    td = TensorDict({"observation": torch.randn(4, 3), "is_init": torch.ones(4, 1, dtype=torch.bool)}, [4])
    torch.manual_seed(3)
    a = actor(td.clone())["action"]
    torch.manual_seed(3)
    b = other(td.clone())["action"]
    assert torch.equal(a, b)


def test_bad_input():
    actor = make_actor()
    with pytest.raises(KeyError, match="InitTracker"):
        actor(TensorDict({"observation": torch.randn(2, 3)}, [2]))
    with pytest.raises(ValueError, match="features"):
        actor(TensorDict({"observation": torch.randn(2, 5), "is_init": torch.ones(2, 1, dtype=torch.bool)}, [2]))
    with pytest.raises(ValueError, match="finite"):
        make_actor().set_target_return(float("nan"))


def test_discrete_actor_respects_action_mask():
    gen = make_trajectory_generator(3, 4, latent_shape=LATENT, context_length=2, hidden=16, n_layers=1, n_heads=2,
                                    max_timestep=16, discrete=True)
    actor = LPTActor(make_prior(LATENT), gen, make_return_head(LATENT), target_return=1.0, langevin_steps=2).eval()
    mask = torch.tensor([[False, False, True, False], [True, False, False, False]])
    out = actor(TensorDict({"observation": torch.randn(2, 3), "is_init": torch.ones(2, 1, dtype=torch.bool),
                            "action_mask": mask}, [2]))
    assert torch.equal(out["action"].bool(), mask)


def test_posteriors_plan_starts_at_a_bank_row_near_each_envs_target():
    """plan_init='posteriors': each env's plan is drawn among the k bank rows whose returns are nearest its target."""
    bank = torch.arange(6.0)[:, None, None].expand(6, *LATENT).clone()  # row i is all i: which row is readable
    returns = torch.tensor([0.0, 10.0, 20.0, 30.0, 40.0, 50.0])
    actor = make_actor(plan_init="posteriors", plan_bank=PlanBank(bank, returns), plan_bank_k=2, langevin_steps=0)
    N = 200
    td = TensorDict({"observation": torch.randn(N, 3), "is_init": torch.ones(N, 1, dtype=torch.bool),
                     "target_return": torch.tensor([[48.0], [1.0]]).repeat(N // 2, 1)}, [N])
    torch.manual_seed(0)
    z0 = actor(td)["next", "lpt_z0"]
    rows = z0[:, 0, 0]
    assert torch.equal(z0, rows[:, None, None].expand_as(z0))  # a bank row, unchanged (0 steps)
    high, low = set(rows[0::2].tolist()), set(rows[1::2].tolist())
    assert high == {4.0, 5.0} and low == {0.0, 1.0}  # the 2 nearest of each target, both drawn
    # with Langevin steps the draw is where the paper's chain starts: a different plan, near the start
    actor.langevin_steps = 3
    torch.manual_seed(0)
    moved = actor(td)["next", "lpt_z0"]
    assert not torch.equal(moved, z0) and (moved - z0).abs().mean() < 1.0
    # the actor holds the bank as its PlanStart; one PlanStart given whole plans the same
    assert torch.equal(actor.plan_start.bank.returns, returns)
    same = LPTActor(actor.prior, actor.trajectory_generator, actor.return_head, target_return=1.0, langevin_steps=3,
                    plan_start=PlanStart("posteriors", bank=PlanBank(bank, returns), k=2)).eval()
    torch.manual_seed(0)
    assert torch.equal(same(td)["next", "lpt_z0"], moved)
    with pytest.raises(ValueError, match="not both"):
        make_actor(plan_start=actor.plan_start, plan_bank_k=2)


def test_posteriors_near_the_start_plan_the_bank_row_that_started_nearest_in_normalised_units():
    """plan_bank_start_k: among the k rows nearest the target, the draw is among those whose first observation is
    nearest the env's, measured in the generator's normalised units (obs_scale 100 on dim 1 makes it count
    1/100); a replan draws near the observation it replans from."""
    gen = make_trajectory_generator(3, 1, latent_shape=LATENT, context_length=4, hidden=16, n_layers=1, n_heads=2,
                                    max_timestep=64, obs_loc=torch.tensor([1.0, 0.0, 0.0]),
                                    obs_scale=torch.tensor([1.0, 100.0, 1.0]))
    bank = torch.arange(4.0)[:, None, None].expand(4, *LATENT).clone()
    returns = torch.tensor([10.0, 10.0, 10.0, 0.0])
    first = torch.tensor([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [1.0, 40.0, 0.0], [1.0, 0.0, 0.0]])
    actor = LPTActor(make_prior(LATENT), gen, make_return_head(LATENT), target_return=10.0, plan_init="posteriors",
                     plan_bank=PlanBank(bank, returns, first), plan_bank_k=3, plan_bank_start_k=1,
                     langevin_steps=0).eval()
    obs = torch.tensor([[1.0, 0.0, 0.0], [2.6, 0.0, 0.0], [0.1, 0.0, 0.0]])
    td = TensorDict({"observation": obs, "is_init": torch.ones(3, 1, dtype=torch.bool)}, [3])
    out = actor(td)
    # env 0 starts at (1, 0): raw distances 1 (row 0), 2 (row 1), 40 (row 2), 0 (row 3, but return 0: not among
    # the k = 3); normalised, row 2 is 0.4 away and nearest. Env 1 (2.6, 0): row 1 (0.4). Env 2 (0.1, 0): row 0.
    assert out["next", "lpt_z0"][:, 0, 0].tolist() == [2.0, 1.0, 0.0]
    assert torch.equal(actor.plan_start.bank.first_obs, first)
    # a replan mid-episode draws near the current observation
    nxt = out["next"].clone().set("observation", torch.tensor([[0.0, 0.0, 0.0]] * 3))
    nxt.set("is_init", torch.zeros(3, 1, dtype=torch.bool)).set("lpt_replan", torch.tensor([[True], [False], [False]]))
    again = actor(nxt)["next", "lpt_z0"][:, 0, 0]
    assert again.tolist() == [0.0, 1.0, 0.0]  # env 0 now at (0, 0): row 0; the others keep their plans
    with pytest.raises(ValueError, match="pass observation="):
        actor.plan(2)
    with pytest.raises(ValueError, match=r"the PlanBank needs first_obs \[M, obs_dim\]"):
        LPTActor(make_prior(LATENT), gen, make_return_head(LATENT), target_return=1.0, plan_init="posteriors",
                 plan_bank=PlanBank(bank, returns), plan_bank_start_k=1)
    with pytest.raises(ValueError, match=r"first_obs must be \[4, 3\], got \(4, 2\)"):
        LPTActor(make_prior(LATENT), gen, make_return_head(LATENT), target_return=1.0, plan_init="posteriors",
                 plan_bank=PlanBank(bank, returns, first[:, :2]), plan_bank_start_k=1)
    with pytest.raises(ValueError, match="plan_bank_start_k must be an int >= 0"):
        LPTActor(make_prior(LATENT), gen, make_return_head(LATENT), target_return=1.0, plan_init="posteriors",
                 plan_bank=PlanBank(bank, returns, first), plan_bank_start_k=-1)
    with pytest.raises(ValueError, match="need(s)? plan_init=posteriors"):
        LPTActor(make_prior(LATENT), gen, make_return_head(LATENT), target_return=1.0, plan_bank_start_k=2)


def test_posteriors_plan_init_refuses_a_bad_bank():
    bank, returns = torch.randn(3, *LATENT), torch.tensor([1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="needs plan_bank"):
        make_actor(plan_init="posteriors")
    with pytest.raises(ValueError, match="must be \\[M >= 1, \\*\\(2, 8\\)\\]"):
        make_actor(plan_init="posteriors", plan_bank=PlanBank(bank[:, 0], returns))
    with pytest.raises(TypeError, match="plan_bank must be a torchrl_lpt.planning.PlanBank, got a tuple: pass PlanBank"):
        make_actor(plan_init="posteriors", plan_bank=(bank, returns))
    with pytest.raises(ValueError, match="plan_bank_k must be"):
        make_actor(plan_init="posteriors", plan_bank=PlanBank(bank, returns), plan_bank_k=0)
    with pytest.raises(ValueError, match="plan_bank chooses among posteriors: it needs plan_init=posteriors"):
        make_actor(plan_init="noise", plan_bank=PlanBank(bank, returns))
    with pytest.raises(ValueError, match="init_chain of shape \\(2, 8\\), got \\(8,\\)"):
        make_actor(init_chain=bank[0, 0])
    with pytest.raises(ValueError, match="'noise', 'chain' or 'posteriors'"):
        make_actor(plan_init="bank")
