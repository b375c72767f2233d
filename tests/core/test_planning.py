"""torchrl_lpt.planning: the plan bank, the one draw of plan starts, and the rules, each checked where a value
enters."""
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from torchrl_lpt.config import check_bank_options
from torchrl_lpt.planning import (PlanBank, PlanStart, best_chain, check_target, draw_starts,
                                  first_observations, nearest_return_rows, resolve_target)

ROWS = torch.arange(5.0)[:, None].repeat(1, 3)  # bank row i is all i: which row was drawn is readable
RETURNS = torch.tensor([5.0, -1.0, 2.0, 9.0, 3.0])


def drawn_rows(start, y, **kw):
    return draw_starts(start, y, **kw)[:, 0].long().tolist()


def test_the_draw_is_a_row_among_the_k_nearest_returns_picked_by_the_generator():
    start = PlanStart("posteriors", bank=PlanBank(ROWS, RETURNS), k=2)
    y = torch.tensor([2.4, 100.0, 2.4, 4.0])
    # by hand: |returns - 2.4| ranks rows 2 (0.4), 4 (0.6); for 100 rows 3 (91), 0 (95); for 4.0 rows 4 (1), 0 (1)
    # or 2 (2): a tie at 1 between rows 4 and 0; each plan picks one of its two with the generator
    nearest = [[2, 4], [3, 0], [2, 4]]
    pick = torch.randint(2, (4, 1), generator=torch.Generator().manual_seed(0)).flatten().tolist()
    rows = drawn_rows(start, y, generator=torch.Generator().manual_seed(0))
    assert rows[:3] == [nearest[i][pick[i]] for i in range(3)] and rows[3] in (4, 0)
    # the same seed, the same draws; many draws reach both rows, and only those
    many = torch.full((400,), 2.4)
    a = drawn_rows(start, many, generator=torch.Generator().manual_seed(1))
    assert a == drawn_rows(start, many, generator=torch.Generator().manual_seed(1)) and set(a) == {2, 4}
    # k above the bank's size: every row
    wide = PlanStart("posteriors", bank=PlanBank(ROWS, RETURNS), k=10)
    assert set(drawn_rows(wide, torch.zeros(400), generator=torch.Generator().manual_seed(1))) == set(range(5))


def test_the_draw_near_the_start_picks_among_the_nearest_starts_of_the_k_nearest_returns_in_normalised_units():
    bank = torch.arange(6.0)[:, None].repeat(1, 3)
    returns = torch.tensor([0.0, 10.0, 11.0, 12.0, 13.0, 50.0])
    first = torch.tensor([[0.0, 0.0], [0.0, 0.0], [5.0, 5.0], [1.0, 0.0], [5.0, 4.0], [0.0, 0.1]])
    start = PlanStart("posteriors", bank=PlanBank(bank, returns, first), k=4, start_k=2)
    y, obs = torch.full((600,), 11.5), torch.tensor([[0.0, 0.0]] * 300 + [[5.0, 5.0]] * 300)
    rows = drawn_rows(start, y, observation=obs, generator=torch.Generator().manual_seed(0))
    # the 4 returns nearest 11.5 are rows 1-4 (row 5 starts at (0, 0.1) but earned 50); of those, the 2 that
    # started nearest (0, 0) are rows 1 (0) and 3 (1), nearest (5, 5) rows 2 (0) and 4 (1)
    assert set(rows[:300]) == {1, 3} and set(rows[300:]) == {2, 4}
    one = PlanStart("posteriors", bank=PlanBank(bank, returns, first), k=4, start_k=1)
    assert drawn_rows(one, y[:2], observation=torch.tensor([[4.9, 4.2], [0.9, 0.1]])) == [4, 3]
    # distances after normalize: dim 1 scaled down 100x, (0.9, 4) is nearest row 3's (1, 0), not row 4's (5, 4)
    assert drawn_rows(one, y[:1], observation=torch.tensor([[0.9, 4.0]]),
                      normalize=lambda o: o / torch.tensor([1.0, 100.0])) == [3]
    with pytest.raises(ValueError, match=r"pass observation= \[600, 2\], got None"):
        draw_starts(start, y)
    with pytest.raises(ValueError, match=r"pass observation= \[600, 2\], got \(5, 2\)"):
        draw_starts(start, y, observation=obs[:5])


def test_the_chain_start_is_the_chain_for_every_plan_and_noise_is_left_to_the_sampler():
    chain = torch.randn(2, 3)
    z0 = draw_starts(PlanStart("chain", chain=chain), torch.zeros(4))
    assert z0.shape == (4, 2, 3) and all(torch.equal(z, chain) for z in z0)
    assert draw_starts(PlanStart(), torch.zeros(4)) is None
    # plan_init None: what is given says which start it is
    assert [PlanStart(chain=chain).init, PlanStart(bank=PlanBank(ROWS, RETURNS)).init, PlanStart().init] == [
        "chain", "posteriors", "noise"]
    assert PlanStart(bank=PlanBank(ROWS, RETURNS)).k == 16


def test_a_bank_is_checked_once_where_it_is_made():
    bank = PlanBank(ROWS.double(), RETURNS.long(), torch.zeros(5, 2, dtype=torch.float64))
    assert bank.z0.dtype == bank.returns.dtype == bank.first_obs.dtype == torch.float32 and len(bank) == 5
    assert torch.equal(bank.rows(torch.tensor([3, 1])).returns, torch.tensor([9.0, -1.0]))
    nan = RETURNS.clone()
    nan[1] = float("nan")
    for args, match in (((ROWS[:, 0], RETURNS), r"z0 must be \[M >= 1, \*latent_shape\], got \(5,\)"),
                        ((ROWS[:0], RETURNS[:0]), r"z0 must be \[M >= 1"),
                        ((ROWS, RETURNS[:3]), r"returns must be \[5\] finite numbers"),
                        ((ROWS, nan), r"returns must be \[5\] finite numbers \(one per z0\), got \[5.0, nan"),
                        ((ROWS * float("inf"), RETURNS), "z0 holds non-finite values"),
                        ((ROWS, RETURNS, torch.zeros(4, 2)), r"first_obs must be \[5, obs_dim\] finite")):
        with pytest.raises(ValueError, match=match):
            PlanBank(*args)


def test_from_chains_keeps_the_trajectories_that_have_a_chain():
    chains = {"z0_chain": ROWS, "z0_chain_valid": torch.tensor([True, False, True, False, True])}
    first = torch.arange(10.0).reshape(5, 2)
    bank = PlanBank.from_chains(chains, RETURNS, first)
    assert torch.equal(bank.z0[:, 0], torch.tensor([0.0, 2.0, 4.0])) and torch.equal(bank.first_obs, first[[0, 2, 4]])
    assert torch.equal(best_chain(chains, RETURNS), ROWS[0])  # return 5: the best of the rows with a chain
    none = {"z0_chain": ROWS, "z0_chain_valid": torch.zeros(5, dtype=torch.bool)}
    assert PlanBank.from_chains(none, RETURNS) is None and best_chain(none, RETURNS) is None
    with pytest.raises(ValueError, match=r"5 chains but returns of shape \(4,\)"):
        PlanBank.from_chains(chains, RETURNS[:4])
    # nearest first, target by target, each row once (3.0 shares rows 4 and 2 with 2.4)
    assert nearest_return_rows(RETURNS, [2.4, 8.0, 3.0], 2).tolist() == [2, 4, 3, 0]


def test_each_planning_rule_is_checked_once_where_the_value_enters():
    bank, chain = PlanBank(ROWS, RETURNS), torch.zeros(2, 3)
    with pytest.raises(TypeError, match="plan_bank must be a torchrl_lpt.planning.PlanBank, got a tuple: pass"):
        PlanStart("posteriors", bank=(ROWS, RETURNS))
    for kw, match in ((dict(init="noise", bank=bank), "^plan_bank chooses among posteriors: it needs plan_init="),
                      (dict(init="chain", chain=chain, k=4), "^plan_bank_k chooses among posteriors"),
                      (dict(init="noise", start_k=2), "^plan_bank_start_k chooses among posteriors"),
                      (dict(init="posteriors"), "plan_init='posteriors' needs plan_bank=PlanBank"),
                      (dict(bank=bank, k=0), "plan_bank_k must be an int >= 1, got 0"),
                      (dict(bank=bank, k=True), "plan_bank_k must be an int >= 1, got True"),
                      (dict(bank=bank, start_k=-1), "plan_bank_start_k must be an int >= 0"),
                      (dict(bank=bank, start_k=1), r"the PlanBank needs first_obs \[M, obs_dim\]"),
                      (dict(init="chain"), r"plan_init='chain' needs init_chain \[\*latent_shape\]"),
                      (dict(init="posteriors", bank=bank, chain=chain), "init_chain is the start of plan_init='chain'"),
                      (dict(chain=chain * float("nan")), "init_chain holds non-finite values"),
                      (dict(init="bank"), "plan_init must be 'noise', 'chain' or 'posteriors', got 'bank'")):
        with pytest.raises(ValueError, match=match):
            PlanStart(**kw)
    check_bank_options("posteriors", k=3, start_k=2)  # the CLIs' explicit flags, by the same rule
    with pytest.raises(ValueError, match=r"^plan_bank_k and plan_bank_start_k choose among posteriors.*'chain'"):
        check_bank_options("chain", k=3, start_k=2)
    # the fit to a model is checked where the start meets it (the actor, the diagnostics)
    with pytest.raises(ValueError, match=r"init_chain of shape \(2, 4\), got \(2, 3\)"):
        PlanStart(chain=chain).fits((2, 4), 2)
    with pytest.raises(ValueError, match=r"first_obs must be \[5, 3\], got \(5, 2\)"):
        PlanStart(bank=PlanBank(ROWS, RETURNS, torch.zeros(5, 2)), start_k=1).fits((3,), 3)


def test_the_target_is_resolved_and_checked_once():
    cfg = SimpleNamespace(env_target=7.0, name="p")
    targets = (None, "env_target", "ref_max", "2.5", 4)
    assert [resolve_target(t, cfg, {"return_max": 3.0}, (0.0, 9.0)) for t in targets] == [3.0, 7.0, 9.0, 2.5, 4.0]
    with pytest.raises(ValueError, match=r"^target return: target return y must be finite, got \[nan\]"):
        resolve_target("nan", cfg, {"return_max": 3.0})
    with pytest.raises(ValueError, match="^LPTActor: y: target return y must be finite"):
        check_target([1.0, float("inf")], "LPTActor: y")
    with pytest.raises(ValueError, match="'high' is not a number nor one of"):
        resolve_target("high", cfg, {"return_max": 3.0})
    # the plan-bank rule and the target's finiteness are written once in the package
    src = "\n".join(p.read_text() for p in (Path(__file__).parents[2] / "torchrl_lpt").rglob("*.py")
                    if "baselines" not in p.parts)  # the DT baseline has a target of its own
    assert src.count("among posteriors: ") == 1 and src.count("must be finite, got") == 1


def test_from_config_gives_the_runs_start_and_falls_back_to_noise_before_any_chain():
    chains = {"z0_chain": ROWS, "z0_chain_valid": torch.tensor([True, False, True, False, True])}
    cfg = SimpleNamespace(plan_init="chain", plan_bank="chains", plan_bank_k=2, plan_bank_start_k=0)
    assert torch.equal(PlanStart.from_config(cfg, chains, RETURNS).chain, ROWS[0])
    cfg.plan_init = "posteriors"
    start = PlanStart.from_config(cfg, chains, RETURNS)
    assert (start.init, start.k, len(start.bank), start.bank.first_obs) == ("posteriors", 2, 3, None)
    data = SimpleNamespace(data={"observation": torch.arange(30.0).reshape(5, 3, 2)})
    cfg.plan_bank_start_k = 1
    near = PlanStart.from_config(cfg, chains, RETURNS, dataset=data)
    assert near.start_k == 1 and torch.equal(near.bank.first_obs, first_observations(data)[[0, 2, 4]])
    with pytest.raises(ValueError, match="pass dataset="):
        PlanStart.from_config(cfg, chains, RETURNS)
    none = {"z0_chain": ROWS, "z0_chain_valid": torch.zeros(5, dtype=torch.bool)}
    assert PlanStart.from_config(cfg, none, RETURNS, dataset=data).init == "noise"  # step 0: nothing stored yet
    cfg.plan_bank = "fresh"
    with pytest.raises(ValueError, match="pass loss=, dataset= .* and targets="):
        PlanStart.from_config(cfg, chains, RETURNS, dataset=data)
