"""The ESPER opponent's deviation rule, the behaviour policies, and policy evaluation."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from torchrl_lpt.envs.connect_four import ConnectFourEnv, ESPEROpponent
from torchrl_lpt.envs.connect_four.policies import (
    OptimalPolicy,
    RandomPolicy,
    SpecialisedPolicy,
    evaluate_policy,
    play_games,
)
from torchrl_lpt.envs.connect_four.solver import ConnectFourSolver, play_moves

N = 6000  # draws per frequency check; 4 standard deviations of a rate near 0.2 is 0.021


@pytest.fixture(scope="module")
def solver():
    return ConnectFourSolver(cache_dir=False, tt_log2=18)


def _copies(columns, n):
    cur, mask, _ = play_moves(columns)
    return np.full(n, cur, dtype=np.uint64), np.full(n, mask, dtype=np.uint64)


def test_opponent_deviates_only_when_column_6_is_best(solver):
    opponent = ESPEROpponent(solver, seed=0)
    # the agent has three in column 6: blocking there is the opponent's only good move
    cols = opponent(*_copies([6, 0, 6, 0, 6], N))
    assert solver.best_column(*play_moves([6, 0, 6, 0, 6])[:2]) == 6
    deviated = cols != 6
    assert abs(deviated.mean() - 0.2) < 0.021
    counts = np.bincount(cols[deviated], minlength=7)
    assert counts[6] == 0 and np.all(np.abs(counts[:6] / deviated.sum() - 1 / 6) < 0.04)
    # the same threat in column 0: best is 0, the opponent never deviates
    cols = opponent(*_copies([0, 6, 0, 6, 0], N))
    assert (cols == 0).all()


def test_opponent_deviation_skips_full_columns(solver):
    # columns 0..5 full without a four: column 6 is best (the only legal one), and no column
    # among 0..5 is open to deviate to
    prefix = [0, 1, 0, 1, 1, 0, 1, 0, 0, 1, 0, 1,  # columns 0 and 1 full, no four
              2, 3, 2, 3, 3, 2, 3, 2, 2, 3, 2, 3,  # columns 2 and 3 full
              4, 5, 4, 5, 5, 4, 5, 4, 4, 5, 4, 5]  # columns 4 and 5 full
    opponent = ESPEROpponent(solver, seed=1)
    cur, mask, moves = play_moves(prefix + [6])
    cols = opponent(np.full(200, cur, dtype=np.uint64), np.full(200, mask, dtype=np.uint64))
    assert moves == 37 and (cols == 6).all()  # no legal column among 0..5: it keeps the best one


def test_specialised_policy_frequencies():
    policy = SpecialisedPolicy(seed=0)
    # fewer than 5 own stones: always column 6 (here 2 own stones)
    agent, mask = _copies([6, 0, 6, 1], 500)
    assert (policy.act(agent, mask) == 6).all()
    # 5 own stones: column 6 with probability 0.1, else uniform over 0..5
    agent, mask = _copies([0, 1, 0, 1, 2, 1, 2, 3, 4, 3], N)
    cols = policy.act(agent, mask)
    freq = np.bincount(cols, minlength=7) / N
    assert abs(freq[6] - 0.1) < 0.016 and np.all(np.abs(freq[:6] - 0.15) < 0.019)
    # a full pick is replaced by the leftmost open column, as the env would do
    agent, mask = _copies([6, 6, 6, 6, 6, 6], 10)  # column 6 full after 3 own stones
    assert (SpecialisedPolicy(seed=0).act(agent, mask) == 0).all()


def test_optimal_and_random_policies_play_legal_columns(solver):
    agent, mask = _copies([3, 3, 3, 3, 3, 3, 2, 2, 2, 2, 2, 2], 400)  # columns 2 and 3 full
    for policy in (OptimalPolicy(solver, epsilon=1.0, seed=0), RandomPolicy(seed=0)):
        cols = policy.act(agent, mask)
        assert set(np.unique(cols).tolist()) == {0, 1, 4, 5, 6}
    greedy = OptimalPolicy(solver, epsilon=0.0)
    cur, mask, _ = play_moves([5, 0, 5, 1, 5, 6])
    assert greedy.act(np.array([cur], np.uint64), np.array([mask], np.uint64)).tolist() == [5]


def test_policies_write_one_hot_actions_in_the_env(solver):
    env = ConnectFourEnv([5], solver=solver, seed=0)
    td = SpecialisedPolicy(seed=0)(env.reset())
    assert td["action"].shape == (5, 7) and td["action"].dtype == torch.bool
    assert td["action"].int().argmax(-1).tolist() == [6] * 5 and td["action"].sum().item() == 5


def test_play_games_is_exact_in_count_and_reproducible(solver):
    returns = play_games(SpecialisedPolicy(), 24, n_envs=8, seed=3, solver=solver)
    assert returns.shape == (24,) and set(np.unique(returns).tolist()) <= {-1.0, 0.0, 1.0}
    assert np.array_equal(returns, play_games(SpecialisedPolicy(), 24, n_envs=8, seed=3, solver=solver))
    assert evaluate_policy(SpecialisedPolicy(), 24, n_envs=8, seed=3, solver=solver) == pytest.approx(returns.mean())

    def leftmost(td):  # any TorchRL-style callable works
        td["action"] = torch.nn.functional.one_hot(td["action_mask"].int().argmax(-1), 7).bool()
        return td

    assert play_games(leftmost, 5, n_envs=5, solver=solver).shape == (5,)
    with pytest.raises(ValueError, match="n_games must be >= 1"):
        play_games(leftmost, 0, solver=solver)
