"""Plan diagnostics: zero where the generator cannot see z, clearly positive where the plan is the only cue."""
import pytest
import torch
from tensordict import TensorDict

from test_core_learning import fit, two_mode_dataset
from torchrl_lpt import LPTLoss
from torchrl_lpt.diagnostics import action_log_prob_per_step, plan_diagnostics
from torchrl_lpt.modules import make_prior, make_return_head, make_trajectory_generator
from torchrl_lpt.planning import PlanBank, PlanStart

LATENT = (2, 8)


def make_loss(**gen_kw):
    prior = make_prior(LATENT, "mlp")
    gen = make_trajectory_generator(2, 1, latent_shape=LATENT, context_length=1, hidden=32, n_layers=1, n_heads=2,
                                    max_timestep=8, dropout=0.0, action_low=-1.0, action_high=1.0, **gen_kw)
    head = make_return_head(LATENT, hidden=32, return_loc=0.5, return_scale=0.5, sigma=0.5)
    return LPTLoss(prior, gen, head, langevin_steps=15, langevin_steps_persistent=3, langevin_step_size=0.1)


def trained(loss, steps=150):
    fit(loss, two_mode_dataset(), steps=steps)
    return loss


def test_a_generator_blind_to_z_has_exactly_zero_information_gain():
    loss = make_loss(latent_init="gpt", action_std=1.0)  # the paper's model (exact zeros, no rounding)
    for block in loss.trajectory_generator.module.blocks:  # cut the z pathway: cross-attention adds 0
        torch.nn.init.zeros_(block.cross.proj.weight)
        torch.nn.init.zeros_(block.cross.proj.bias)
    d = plan_diagnostics(loss.eval(), two_mode_dataset(16), target_return=1.0, posterior_steps=5, plan_steps=5)
    assert d.info_gain == 0.0 and d.info_gain_other == 0.0 and d.info_gain_future == 0.0
    assert d.plan_gain_top == 0.0 and d.posterior_gain_top == 0.0 and d.plan_gain_top_matched == 0.0
    assert d.posterior_gain_top_other == 0.0


def test_information_gain_is_the_per_step_log_likelihood_difference():
    loss = make_loss(latent_init="default").eval()
    data = two_mode_dataset(8)
    z_a, z_b = torch.randn(8, *LATENT), torch.randn(8, *LATENT)
    gen = loss.trajectory_generator.module
    with torch.no_grad():  # independent of step_log_prob: the Gaussian written out
        mu_a, mu_b = (gen(data["observation"], data["action"], z) for z in (z_a, z_b))
    c = 0.5 / gen.action_std ** 2
    expected = (-c * (data["action"] - mu_a).pow(2).sum(-1) + c * (data["action"] - mu_b).pow(2).sum(-1)).mean(-1)
    got = action_log_prob_per_step(loss, data, z_a) - action_log_prob_per_step(loss, data, z_b)
    torch.testing.assert_close(got, expected)


def test_when_only_the_plan_tells_the_mode_the_diagnostics_see_it():
    # K = 1: the generator sees s_t only, and states carry no hint of the mode (+0.8 vs -0.8),
    # so a model that explains the actions must read the mode from z.
    torch.manual_seed(0)
    loss = trained(make_loss(latent_init="default"))
    held = two_mode_dataset(32)
    d = plan_diagnostics(loss, held, target_return=1.0, posterior_steps=30, plan_steps=50)
    # knowing the mode is worth ~0.8^2/2 = 0.32 nats per step against a prior plan that is
    # either mode at random; half of that already shows the plan is used.
    assert d.info_gain > 0.15, d
    assert d.info_gain_other > 0.15, d
    assert d.info_gain_future > 0.15, d  # the mode read off the first half predicts the second
    assert d.chain_distance_ratio < 0.95, d
    assert d.energy_end < d.energy_start, d
    # planning for y = 1 gives the high-return trajectories (mode A) their own posterior's likelihood
    assert d.plan_gain_top > 0.5 * d.posterior_gain_top > 0, d
    assert abs(d.plan_return_pred - 1.0) < 0.3, d
    # planned for their own returns (about 1) the same holds
    assert d.plan_gain_top_matched > 0.5 * d.posterior_gain_top, d
    # every top trajectory is mode A: another one's posterior tells as much as its own
    assert d.posterior_gain_top_other > 0.5 * d.posterior_gain_top, d
    # a target that is not the top trajectories' return (y = 0, the other mode) plans the other
    # behaviour: the top trajectories get less likely than under a prior plan; the matched plan does not care
    low = plan_diagnostics(loss, held, target_return=0.0, posterior_steps=30, plan_steps=50)
    assert low.plan_gain_top < 0 < 0.5 * low.posterior_gain_top < low.plan_gain_top_matched, low


def test_when_the_best_trajectories_differ_in_what_the_return_does_not_tell_no_plan_from_y_fits_them():
    # two behaviours earn y = 1 (push +0.8 or -0.8), a third earns y = 0 (push 0); states tell nothing.
    # Each top trajectory's own posterior knows its sign; another top trajectory's posterior, or a
    # plan for y = 1, has the wrong sign about half the time: the gap is not planning's to close.
    def three_groups(n):
        group = torch.arange(n) % 3
        push = torch.tensor([0.8, -0.8, 0.0])[group]
        data = two_mode_dataset(n)
        data["action"] = (push[:, None, None] + 0.1 * torch.randn(n, 8, 1)).clamp(-1, 1)
        data["return"] = (group < 2).float() + 0.05 * torch.randn(n)
        return data

    torch.manual_seed(0)
    loss = make_loss(latent_init="default")
    fit(loss, three_groups(96), steps=150)
    d = plan_diagnostics(loss, three_groups(48), target_return=1.0, posterior_steps=30, plan_steps=50)
    assert d.posterior_gain_top > 0.15, d
    assert d.posterior_gain_top_other < 0.5 * d.posterior_gain_top, d
    assert d.plan_gain_top < 0.5 * d.posterior_gain_top, d


def test_bad_input_is_named():
    loss = make_loss().eval()
    with pytest.raises(ValueError, match="at least 2 trajectories"):
        plan_diagnostics(loss, two_mode_dataset(1), target_return=1.0)
    with pytest.raises(ValueError, match="target_return: target return y must be finite"):
        plan_diagnostics(loss, two_mode_dataset(4), target_return=float("nan"))
    with pytest.raises(ValueError, match="prior_draws must be >= 1, got 0"):
        plan_diagnostics(loss, two_mode_dataset(4), target_return=1.0, prior_draws=0)


def test_one_step_trajectories_are_diagnosed():
    # a 1-step trajectory has no second half; its first half is that step (no empty mask row)
    data = two_mode_dataset(6)
    data["mask"][0, 1:] = False
    d = plan_diagnostics(make_loss().eval(), data, target_return=1.0, posterior_steps=3, plan_steps=3)
    assert d.info_gain_future == d.info_gain_future  # not NaN


def test_trajectories_of_unequal_length_give_the_same_figures_grouped_by_length():
    """bucket_by_length in the diagnostics (the posterior chains and every per-step likelihood run on length
    groups): the same figures as on the padded batch, to float rounding."""
    from dataclasses import asdict

    torch.manual_seed(0)
    gen = make_trajectory_generator(2, 1, latent_shape=LATENT, context_length=2, hidden=32, n_layers=1, n_heads=2,
                                    max_timestep=700, dropout=0.0, action_low=-1.0, action_high=1.0)
    loss = LPTLoss(make_prior(LATENT, "mlp"), gen, make_return_head(LATENT, hidden=32), langevin_step_size=0.1).eval()
    T = 600
    lengths = torch.tensor([600, 2, 550, 5, 3, 7, 600, 4])
    data = TensorDict({"observation": torch.randn(8, T, 2), "action": torch.rand(8, T, 1) * 2 - 1,
                       "return": torch.rand(8), "mask": torch.arange(T)[None] < lengths[:, None]}, [8])
    seen = []
    hook = loss.trajectory_generator.module.register_forward_pre_hook(lambda m, args: seen.append(args[0].shape[:2]))
    figures = {}
    for grouped in (False, True):
        loss.bucket_by_length = grouped
        seen.clear()
        figures[grouped] = asdict(plan_diagnostics(loss, data, target_return=1.0, posterior_steps=4, plan_steps=3))
        assert any(t < T for _, t in seen) == grouped, seen  # the grouped run cut the short rows
    hook.remove()
    assert figures[True].keys() == figures[False].keys()
    for key, value in figures[False].items():
        if isinstance(value, float):
            assert figures[True][key] == pytest.approx(value, rel=1e-4, abs=1e-5), key


def test_several_guidance_weights_share_the_posterior_and_plan_each():
    """One call with (w1, w5): the same posterior figures for both weights, w1's plan as in a call with w1
    alone, and a larger w pushes the plan's predicted return towards a target above the data."""
    torch.manual_seed(0)
    loss = trained(make_loss()).eval()
    data = two_mode_dataset(16)
    kw = dict(target_return=1.5, seed=3, posterior_steps=5, plan_steps=30)
    one = plan_diagnostics(loss, data, guidance_weight=1.0, **kw)
    both = plan_diagnostics(loss, data, guidance_weight=(1.0, 5.0), **kw)
    assert isinstance(both, list) and len(both) == 2
    for f, a in both[0].to_dict().items():
        b, c = both[1].to_dict()[f], one.to_dict()[f]
        if not f.startswith("plan_"):
            assert a == b, f
        # the top trajectories' prior baseline has draws of its own: only the plans for their own returns,
        # drawn after every weight's plan, differ from a call with w1 alone
        if f != "plan_gain_top_matched":
            assert a == c, f
    assert both[1].plan_return_pred > both[0].plan_return_pred
    with pytest.raises(ValueError, match="non-empty sequence"):
        plan_diagnostics(loss, data, guidance_weight=(), **kw)


def test_guidance_that_moves_the_plans_away_from_the_target_is_named():
    from dataclasses import replace
    from torchrl_lpt.diagnostics import unstable_guidance

    loss = make_loss().eval()
    base = replace(plan_diagnostics(loss, two_mode_dataset(4), target_return=1.0, posterior_steps=2, plan_steps=2),
                   target_return=52.0)
    plain, closer, away = (replace(base, plan_return_pred=r) for r in (49.7, 51.5, 3.4))  # maze2d-medium, w = 1 / 3
    assert unstable_guidance(plain, closer, return_std=8.7) is None
    assert unstable_guidance(replace(base, plan_return_pred=31.6), replace(base, plan_return_pred=44.4), 8.7) is None
    assert unstable_guidance(plain, replace(base, plan_return_pred=41.5), return_std=8.7) is None  # within the spread
    warning = unstable_guidance(plain, away, return_std=8.7)
    assert "a return of 3.4 for the plans of the larger guidance weight, aimed at y = 52: farther from y than the " \
           "smaller weight's plans (49.7" in warning
    assert "r(U(z))" not in warning and "||z0||" not in warning  # printed without --verbose: plain words
    assert "plan_step_size" in warning and "plan_langevin_steps" in warning
    with pytest.raises(ValueError, match="different targets: 52.0 and 10.0"):
        unstable_guidance(plain, replace(away, target_return=10.0), 8.7)
    with pytest.raises(ValueError, match="return_std must be >= 0"):
        unstable_guidance(plain, away, float("nan"))


def test_plans_from_a_bank_of_posteriors_are_the_posteriors_near_the_target():
    """plan_bank (plan_init='posteriors'): a plan for y is a posterior of a trajectory whose return is near y."""
    from torchrl_lpt.langevin import posterior_chains

    torch.manual_seed(0)
    loss = trained(make_loss(latent_init="default"))
    train = two_mode_dataset(32)
    z0, _, _ = posterior_chains(loss, train.exclude("z0_chain", "z0_chain_valid"), n_chains=1, n_steps=30,
                                generator=torch.Generator().manual_seed(0))
    bank = PlanBank(z0[0], train["return"])
    held = two_mode_dataset(32)
    kw = dict(posterior_steps=30, plan_steps=0, plan_start=PlanStart("posteriors", bank=bank, k=8))
    high = plan_diagnostics(loss, held, target_return=1.0, **kw)
    # the 8 nearest y = 1 are mode-A posteriors: the top trajectories (mode A) as likely as under their own
    assert high.plan_gain_top > 0.5 * high.posterior_gain_top > 0, high
    low = plan_diagnostics(loss, held, target_return=0.0, **kw)
    assert low.plan_gain_top < 0 < low.posterior_gain_top, low  # mode-B posteriors: the other behaviour
    # the draws follow the bank's returns: labelled the other way round, y = 1 draws mode-B posteriors
    swapped = plan_diagnostics(loss, held, target_return=1.0,
                               **(kw | dict(plan_start=PlanStart(bank=PlanBank(bank.z0, 1 - bank.returns), k=8))))
    assert swapped.plan_gain_top < 0, swapped
    # k = 1 and no step: the plan is the bank row whose return is nearest the target
    one = plan_diagnostics(loss, held, target_return=1.0, **(kw | dict(plan_start=PlanStart(bank=bank, k=1))))
    nearest = bank.z0[(bank.returns - 1.0).abs().argmin()]
    assert one.plan_z0_norm == pytest.approx(float(nearest.flatten().norm()), rel=1e-5)
    # one chain for every plan: with no step, the plan is that chain
    chain = plan_diagnostics(loss, held, target_return=1.0, **(kw | dict(plan_start=PlanStart(chain=nearest))))
    assert chain.plan_z0_norm == pytest.approx(one.plan_z0_norm, rel=1e-6)
    with pytest.raises(ValueError, match=r"plan_bank's z0 must be \[M >= 1, \*\(2, 8\)\]"):
        plan_diagnostics(loss, held, target_return=1.0, plan_start=PlanStart(bank=PlanBank(bank.z0[:, :1], bank.returns)))


def test_posterior_bank_holds_fresh_posteriors_of_the_trajectories_nearest_each_target():
    from torchrl_lpt.data import TrajectoryDataset

    torch.manual_seed(0)
    loss = trained(make_loss(latent_init="default"))
    data = two_mode_dataset(16)  # even rows: mode A, return about 1; odd rows: mode B, about 0
    dataset = TrajectoryDataset(data)
    bank = PlanBank.infer(loss, dataset, [0.0, 1.0, 1.01], k=2, n_steps=30)
    z0, returns = bank.z0, bank.returns
    expected = []  # nearest first, target by target, each trajectory once (1.01 shares one with 1.0)
    for y in (0.0, 1.0, 1.01):
        expected += [r for r in sorted(range(16), key=lambda i: abs(float(data["return"][i]) - y))[:2] if r not in expected]
    rows = torch.tensor(expected)
    assert torch.equal(returns, data["return"][rows]) and z0.shape == (len(rows), *LATENT)
    assert [r % 2 for r in expected[:4]] == [1, 1, 0, 0] and 4 < len(rows) < 6
    # they are the trajectories' posteriors: each explains its own actions better than the other mode's does
    own = action_log_prob_per_step(loss, data[rows], loss.latent(z0).detach())
    swap = torch.tensor([2, 3, 0, 1])  # a mode-A posterior for the mode-B rows and back
    other = action_log_prob_per_step(loss, data[rows[:4]], loss.latent(z0[swap]).detach())
    assert (own[:4] > other + 0.1).all(), (own, other)
    again = PlanBank.infer(loss, dataset, [0.0, 1.0, 1.01], k=2, n_steps=30)
    assert torch.equal(z0, again.z0) and bank.first_obs is None  # seeded; starts=True keeps the first observations
    assert torch.equal(PlanBank.infer(loss, dataset, [0.0], k=2, n_steps=1, starts=True).first_obs,
                       data["observation"][rows[:2], 0])
    for bad, match in ((dict(targets=[]), "at least one"), (dict(targets=[float("nan")]), "finite"),
                       (dict(targets=[1.0], k=0), "k and n_steps must be >= 1")):
        with pytest.raises(ValueError, match=match):
            PlanBank.infer(loss, dataset, **bad)


def start_mode_dataset(n=64, T=8):
    """Every trajectory earns y = 1; the sign of its first observation's dim 0 tells its behaviour (push +0.8 or
    -0.8), later observations are noise: the return cannot tell a plan which behaviour to play, the start can."""
    sign = torch.where(torch.arange(n) % 2 == 0, 1.0, -1.0)
    obs = torch.randn(n, T, 2)
    obs[:, 0, 0] = 2.0 * sign + 0.1 * torch.randn(n)
    action = (0.8 * sign[:, None, None] + 0.1 * torch.randn(n, T, 1)).clamp(-1, 1)
    return TensorDict({"observation": obs, "action": action, "return": 1.0 + 0.05 * torch.randn(n),
                       "mask": torch.ones(n, T, dtype=torch.bool), "traj_index": torch.arange(n),
                       "z0_chain": torch.zeros(n, 2, 8), "z0_chain_valid": torch.zeros(n, dtype=torch.bool)}, [n])


def test_plans_drawn_near_the_start_reach_the_behaviour_the_return_does_not_tell():
    from torchrl_lpt.langevin import posterior_chains

    torch.manual_seed(0)
    loss = make_loss(latent_init="default")
    train = start_mode_dataset()
    fit(loss, train, steps=150)
    z0, _, _ = posterior_chains(loss, train.exclude("z0_chain", "z0_chain_valid"), n_chains=1, n_steps=30,
                                generator=torch.Generator().manual_seed(0))
    bank = PlanBank(z0[0], train["return"], train["observation"][:, 0])
    held = start_mode_dataset(32)
    kw = dict(posterior_steps=30, plan_steps=0, top=held)
    by_return = plan_diagnostics(loss, held, target_return=1.0, plan_start=PlanStart(bank=bank, k=64), **kw)
    near = plan_diagnostics(loss, held, target_return=1.0, plan_start=PlanStart(bank=bank, k=64, start_k=4), **kw)
    # the return draws either behaviour; the start draws the trajectory's own (its 4 nearest starts share its sign)
    assert near.plan_gain_top > 0.5 * near.posterior_gain_top > 0, near
    assert near.plan_gain_top > by_return.plan_gain_top + 0.25 * near.posterior_gain_top, (near, by_return)

