"""Connect Four players for :class:`~torchrl_lpt.envs.connect_four.ConnectFourEnv`, and their evaluation.

The two behaviour policies of ESPER's dataset (Paster et al., 2022):

* :class:`SpecialisedPolicy` -- column 6 for its first 5 moves, then column 6 with
  probability 0.1 and otherwise a uniformly random column among 0..5;
* :class:`OptimalPolicy` -- the solver's first best column, epsilon-greedy
  (``epsilon=0.01`` in ESPER: a uniformly random legal column with probability epsilon).

Every player is a TorchRL-style callable ``policy(td) -> td`` that reads the board
from ``td["observation"]`` (the agent's view, exact) and writes a one-hot ``"action"``
``[*B, 7]``; :meth:`BoardPolicy.act` is the same decision on bitboards. A chosen
column that is full is replaced by the leftmost open one (the env's ESPER rule),
so the written action is always the column actually played.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
import torch
from tensordict import TensorDictBase

from .env import (
    DEVIATION_COLUMN,
    N_ACTIONS,
    ConnectFourEnv,
    decode_observation,
    default_solver,
    legal_columns,
    remap_illegal,
    stone_count,
)
from .solver import ConnectFourSolver


class BoardPolicy:
    """Base of the board players: subclasses implement :meth:`act`.

    Keyword Args:
        seed: seed of the player's own random draws (see :meth:`set_seed`).
    """

    label = "board"

    def __init__(self, *, seed: int | None = None):
        self.rng = np.random.default_rng(seed)

    def set_seed(self, seed: int | None) -> None:
        self.rng = np.random.default_rng(seed)

    def act(self, agent: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """int64 [N] legal columns for uint64 bitboards ``agent`` (the mover's stones) and ``mask`` [N]."""
        raise NotImplementedError

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        agent, mask = decode_observation(tensordict.get("observation"))
        cols = torch.from_numpy(self.act(agent, mask))
        action = torch.nn.functional.one_hot(cols, N_ACTIONS).bool()
        tensordict.set("action", action.reshape(*tensordict.batch_size, N_ACTIONS).to(tensordict.device))
        return tensordict


class RandomPolicy(BoardPolicy):
    """A uniformly random legal column."""

    label = "random"

    def act(self, agent, mask):
        legal = legal_columns(mask)
        return np.array([self.rng.choice(np.flatnonzero(row)) for row in legal], dtype=np.int64)


class SpecialisedPolicy(BoardPolicy):
    """ESPER's "specialised" player: stakes everything on one column.

    Plays ``column`` for its first ``first_moves`` moves, then ``column`` with probability
    ``column_prob`` and otherwise a uniformly random column among ``0 .. column - 1``
    (a full pick is remapped to the leftmost open column, as the env would).

    Keyword Args:
        first_moves: ESPER's 5.
        column: ESPER's 6 (the rightmost).
        column_prob: ESPER's 0.1.
        seed: seed of the random draws.
    """

    label = "specialised"

    def __init__(self, *, first_moves: int = 5, column: int = DEVIATION_COLUMN, column_prob: float = 0.1,
                 seed: int | None = None):
        super().__init__(seed=seed)
        if not 1 <= column < N_ACTIONS:
            raise ValueError(f"column must be in 1..{N_ACTIONS - 1}, got {column}")
        if not 0.0 <= column_prob <= 1.0:
            raise ValueError(f"column_prob must be in [0, 1], got {column_prob}")
        self.first_moves, self.column, self.column_prob = first_moves, column, column_prob

    def act(self, agent, mask):
        n = len(agent)
        opening = stone_count(agent) < self.first_moves  # own stones = own moves so far
        keep = opening | (self.rng.random(n) < self.column_prob)
        cols = np.where(keep, self.column, self.rng.integers(0, self.column, n))
        return remap_illegal(cols, legal_columns(mask))


class OptimalPolicy(BoardPolicy):
    """The solver's first best column (:meth:`ConnectFourSolver.best_column`), epsilon-greedy.

    Args:
        solver: the solver (default: the process-wide one with the disk cache).

    Keyword Args:
        epsilon: probability of a uniformly random legal column instead (ESPER: 0.01).
        seed: seed of the epsilon draws.
    """

    label = "optimal"

    def __init__(self, solver: ConnectFourSolver | None = None, *, epsilon: float = 0.0, seed: int | None = None):
        super().__init__(seed=seed)
        if not 0.0 <= epsilon <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {epsilon}")
        self.solver = solver if solver is not None else default_solver()
        self.epsilon = epsilon

    def act(self, agent, mask):
        legal = legal_columns(mask)
        explore = self.rng.random(len(agent)) < self.epsilon
        cols = np.empty(len(agent), dtype=np.int64)
        for i in range(len(agent)):
            if explore[i]:
                cols[i] = self.rng.choice(np.flatnonzero(legal[i]))
            else:
                cols[i] = self.solver.best_column(int(agent[i]), int(mask[i]))
        return cols


def play_games(policy: Callable[[TensorDictBase], TensorDictBase], n_games: int, *, env: ConnectFourEnv | None = None,
               n_envs: int = 64, seed: int = 0, solver: ConnectFourSolver | None = None) -> np.ndarray:
    """Returns (+1 / 0 / -1) of ``n_games`` games of ``policy`` against the ESPER opponent.

    Args:
        policy: TorchRL-style callable writing ``"action"`` (one-hot [*B, 7]); a
            :class:`BoardPolicy`, or e.g. an actor module.
        n_games: games to play.

    Keyword Args:
        env: a batched env to play in (e.g. a ``TransformedEnv`` with the actor's
            transforms); default ``ConnectFourEnv(batch_size=[min(n_envs, n_games)])``.
        n_envs: boards stepped together for the default env.
        seed: seeds the env (opponent draws) and, for a :class:`BoardPolicy`, the policy.
        solver: solver of the default env's opponent.

    Returns:
        float32 [n_games]: each board plays its games one after the other and
        contributes the first ``n_games / n_envs`` (rounded) of them, so short games are
        not over-represented.
    """
    if n_games < 1:
        raise ValueError(f"n_games must be >= 1, got {n_games}")
    if env is None:
        env = ConnectFourEnv(batch_size=[min(n_envs, n_games)], solver=solver)
    env.set_seed(seed)
    if isinstance(policy, BoardPolicy):
        policy.set_seed(seed + 1)
    n_boards = max(env.batch_size.numel(), 1)
    quota = np.full(n_boards, n_games // n_boards) + (np.arange(n_boards) < n_games % n_boards)
    returns: list[list[float]] = [[] for _ in range(n_boards)]
    with torch.no_grad():
        td = env.reset()
        while any(len(r) < q for r, q in zip(returns, quota)):
            td = policy(td)
            td, td_next = env.step_and_maybe_reset(td)
            done = td.get(("next", "done")).reshape(n_boards).cpu().numpy()
            reward = td.get(("next", "reward")).reshape(n_boards).cpu().numpy()
            for i in np.flatnonzero(done):
                if len(returns[i]) < quota[i]:
                    returns[i].append(float(reward[i]))
            td = td_next
    return np.array([r for board in returns for r in board], dtype=np.float32)


def evaluate_policy(policy: Callable[[TensorDictBase], TensorDictBase], n_games: int = 100, **kwargs) -> float:
    """Mean return of ``policy`` over ``n_games`` games against the ESPER opponent (see :func:`play_games`)."""
    return float(play_games(policy, n_games, **kwargs).mean())
