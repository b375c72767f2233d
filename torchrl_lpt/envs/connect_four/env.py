"""Connect Four (7 columns x 6 rows) against the ESPER opponent, as a batched TorchRL env.

The agent always moves first. One env step is the agent's move followed, unless
that move ended the game, by the opponent's reply, so the reward (+1 win,
0 draw, -1 loss, only at the end) and the next observation already include the
reply. The opponent (Paster et al., 2022, "You Can't Count on Luck") plays the
game-theoretically best column (the first one, by column order) and, only when
that column is the rightmost (6), plays a uniformly random column among 0..5
with probability 0.2 instead (legal ones; see :class:`ESPEROpponent`).

Observation: the board from the agent's view, one-hot ``[2, 6, 7]`` float32 --
channel 0 the agent's stones, channel 1 the opponent's, rows from the top
(row 0) to the bottom (row 5), columns from left (0) to right (6) -- flattened
in that C order to ``[84]`` by default, i.e. index ``channel * 42 + row * 7 + col``.

Action: a column, one-hot ``[7]`` (TorchRL's ``OneHot`` convention). An illegal
move (a full column) is remapped to the leftmost open column, as in ESPER; the
column actually played is reported as ``("next", "played_column")``. The legal
columns are ``action_mask`` (bool ``[7]``), so masked policies never need the remap.

Boards are kept as bitboards (see :mod:`torchrl_lpt.envs.connect_four.solver`):
``agent`` holds the agent's stones, ``mask`` all stones, both uint64 ``[N]``.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Categorical, Composite, OneHot, Unbounded
from torchrl.envs import EnvBase

from .solver import (
    BOTTOM_MASK,
    COLUMN_MASKS,
    HEIGHT,
    N_CELLS,
    TOP_MASKS,
    WIDTH,
    ConnectFourSolver,
    has_four_each,
)

N_ACTIONS = WIDTH
OBS_SHAPE = (2, HEIGHT, WIDTH)
OBS_DIM = 2 * HEIGHT * WIDTH  # 84
DEVIATION_PROB = 0.2  # ESPER: chance of a random column when the best one is the rightmost
DEVIATION_COLUMN = WIDTH - 1

# bit of the cell at (row from the top, column): column * 7 + (5 - row)
_BIT_INDEX = np.array([[c * (HEIGHT + 1) + (HEIGHT - 1 - r) for c in range(WIDTH)] for r in range(HEIGHT)],
                      dtype=np.uint64)


# --------------------------------------------------------------------------- vectorised rules
def legal_columns(mask: np.ndarray) -> np.ndarray:
    """bool [N, 7]: columns that are not full, for uint64 ``mask`` [N]."""
    return (mask[:, None] & TOP_MASKS[None, :]) == 0


def drop(stones: np.ndarray, mask: np.ndarray, columns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop one stone per board into the (legal) int ``columns`` [N]; return the new ``(stones, mask)``."""
    move = (mask + BOTTOM_MASK) & COLUMN_MASKS[columns]
    return stones | move, mask | move


def remap_illegal(columns: np.ndarray, legal: np.ndarray) -> np.ndarray:
    """ESPER's rule: a full column is replaced by the leftmost open one. int [N] -> int [N]."""
    columns = np.asarray(columns, dtype=np.int64)
    ok = legal[np.arange(len(columns)), columns]
    return np.where(ok, columns, legal.argmax(-1))


def encode_observation(agent: np.ndarray, mask: np.ndarray, *, flatten: bool = True) -> np.ndarray:
    """float32 [N, 84] (or [N, 2, 6, 7]) one-hot board from the agent's view; layout in the module doc."""
    opp = agent ^ mask
    planes = np.stack([(agent[:, None, None] >> _BIT_INDEX) & np.uint64(1),
                       (opp[:, None, None] >> _BIT_INDEX) & np.uint64(1)], axis=1).astype(np.float32)
    return planes.reshape(len(agent), OBS_DIM) if flatten else planes


def decode_observation(observation: np.ndarray | torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`encode_observation`: ``[..., 84]`` or ``[..., 2, 6, 7]`` -> ``(agent, mask)`` uint64 [N]."""
    obs = observation.detach().cpu().numpy() if isinstance(observation, torch.Tensor) else np.asarray(observation)
    if obs.shape[-3:] == OBS_SHAPE:
        obs = obs.reshape(*obs.shape[:-3], OBS_DIM)
    if obs.shape[-1] != OBS_DIM:
        raise ValueError(f"observation must end in [84] or [2, 6, 7], got shape {tuple(obs.shape)}")
    planes = obs.reshape(-1, 2, HEIGHT * WIDTH) > 0.5
    weights = np.uint64(1) << _BIT_INDEX.reshape(-1)
    agent = np.bitwise_or.reduce(np.where(planes[:, 0], weights, np.uint64(0)), axis=-1)
    opp = np.bitwise_or.reduce(np.where(planes[:, 1], weights, np.uint64(0)), axis=-1)
    return agent.astype(np.uint64), (agent | opp).astype(np.uint64)


def stone_count(bitboards: np.ndarray) -> np.ndarray:
    """int64 [N]: number of set bits of uint64 [N] bitboards."""
    return np.bitwise_count(bitboards).astype(np.int64)


# --------------------------------------------------------------------------- the opponent
_DEFAULT_SOLVER: ConnectFourSolver | None = None


def default_solver() -> ConnectFourSolver:
    """The process-wide solver with the default on-disk cache (created on first use)."""
    global _DEFAULT_SOLVER
    if _DEFAULT_SOLVER is None:
        _DEFAULT_SOLVER = ConnectFourSolver()
    return _DEFAULT_SOLVER


class ESPEROpponent:
    """ESPER's stochastic Connect Four opponent (Paster et al., 2022).

    Plays the first column of maximal solver score (:meth:`ConnectFourSolver.best_column`);
    when that column is ``deviation_column`` (the rightmost), it instead plays, with
    probability ``deviation_prob``, a column drawn uniformly from the *legal* columns
    among ``0 .. deviation_column - 1`` (if none is legal it keeps the best column).

    Args:
        solver: the solver (default: :func:`default_solver`).

    Keyword Args:
        deviation_prob: ESPER's 0.2.
        deviation_column: ESPER's rightmost column, 6.
        seed: seed of the deviation draws (reset by :meth:`set_seed`).
    """

    def __init__(self, solver: ConnectFourSolver | None = None, *, deviation_prob: float = DEVIATION_PROB,
                 deviation_column: int = DEVIATION_COLUMN, seed: int | None = None):
        if not 0.0 <= deviation_prob <= 1.0:
            raise ValueError(f"deviation_prob must be in [0, 1], got {deviation_prob}")
        if not 0 <= deviation_column < WIDTH:
            raise ValueError(f"deviation_column must be in 0..{WIDTH - 1}, got {deviation_column}")
        self.solver = solver if solver is not None else default_solver()
        self.deviation_prob = deviation_prob
        self.deviation_column = deviation_column
        self.rng = np.random.default_rng(seed)

    def set_seed(self, seed: int | None) -> None:
        self.rng = np.random.default_rng(seed)

    def best_columns(self, cur: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """int64 [N]: the solver's first best column for the player to move (stones ``cur``)."""
        return np.array([self.solver.best_column(int(c), int(m)) for c, m in zip(cur, mask)], dtype=np.int64)

    def __call__(self, cur: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """int64 [N] columns for the boards where the opponent is to move (its stones ``cur``)."""
        cols = self.best_columns(cur, mask)
        legal = legal_columns(mask)[:, : self.deviation_column]
        deviate = (cols == self.deviation_column) & legal.any(-1)
        deviate &= self.rng.random(len(cols)) < self.deviation_prob
        for i in np.flatnonzero(deviate):
            cols[i] = self.rng.choice(np.flatnonzero(legal[i]))
        return cols


# --------------------------------------------------------------------------- the game
class ConnectFourGame:
    """N Connect Four boards, agent first, the opponent replying inside :meth:`step` (numpy core).

    Args:
        n: number of boards.
        opponent: callable ``(opp_stones, mask) -> columns`` for the boards where it moves
            (default: :class:`ESPEROpponent`).
    """

    def __init__(self, n: int, opponent: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None):
        if n < 1:
            raise ValueError(f"the number of boards must be >= 1, got {n}")
        self.n = n
        self.opponent = opponent if opponent is not None else ESPEROpponent()
        self.agent = np.zeros(n, dtype=np.uint64)
        self.mask = np.zeros(n, dtype=np.uint64)
        self.over = np.zeros(n, dtype=bool)

    def reset(self, which: np.ndarray | None = None) -> None:
        """Empty the boards selected by bool ``which`` [N] (all by default)."""
        which = slice(None) if which is None else np.asarray(which, dtype=bool)
        self.agent[which] = 0
        self.mask[which] = 0
        self.over[which] = False

    def legal(self) -> np.ndarray:
        """bool [N, 7] legal columns (all False on finished boards)."""
        return legal_columns(self.mask) & ~self.over[:, None]

    def step(self, columns: np.ndarray, which: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Agent move (+ opponent reply) on every board, or on the boards selected by ``which``.

        Args:
            columns: int [N] agent columns in ``0..6``; full columns are remapped (ESPER).
            which: optional bool [N]; unselected boards are left as they are (their
                column is ignored and they report no reward, not done, columns -1).

        Returns:
            dict of ``reward`` float32 [N], ``done`` bool [N], ``played_column`` int64 [N]
            (after the remap), ``opponent_column`` int64 [N] (-1 when the opponent did not move).

        Raises:
            ValueError: a column outside ``0..6``, a wrong number of columns, or a move on a
                board whose game is over (reset it first); the message names the boards.
        """
        columns = np.asarray(columns)
        if columns.shape != (self.n,):
            raise ValueError(f"expected {self.n} columns (one per board), got shape {columns.shape}")
        if not np.issubdtype(columns.dtype, np.integer):
            raise ValueError(f"columns must be integers in 0..{WIDTH - 1}, got dtype {columns.dtype}")
        sel = np.ones(self.n, dtype=bool) if which is None else np.asarray(which, dtype=bool)
        bad = np.flatnonzero(sel & ((columns < 0) | (columns >= WIDTH)))
        if len(bad):
            raise ValueError(f"column out of range 0..{WIDTH - 1} on board(s) {bad.tolist()}: "
                             f"{columns[bad].tolist()}")
        finished = np.flatnonzero(sel & self.over)
        if len(finished):
            raise ValueError(f"board(s) {finished.tolist()} already finished; reset them before moving again")
        idx = np.flatnonzero(sel)
        reward = np.zeros(self.n, dtype=np.float32)
        done = np.zeros(self.n, dtype=bool)
        played = np.full(self.n, -1, dtype=np.int64)
        opp_col = np.full(self.n, -1, dtype=np.int64)
        agent, mask = self.agent[idx], self.mask[idx]
        played[idx] = remap_illegal(columns[idx], legal_columns(mask))
        agent, mask = drop(agent, mask, played[idx])
        won = has_four_each(agent)
        over = won | (stone_count(mask) == N_CELLS)
        todo = np.flatnonzero(~over)  # positions in idx where the opponent replies
        if len(todo):
            opp = agent[todo] ^ mask[todo]
            cols = np.asarray(self.opponent(opp, mask[todo]), dtype=np.int64)
            opp, mask[todo] = drop(opp, mask[todo], cols)
            opp_col[idx[todo]] = cols
            lost = has_four_each(opp)
            reward[idx[todo[lost]]] = -1.0
            over[todo] = lost | (stone_count(mask[todo]) == N_CELLS)
        reward[idx[won]] = 1.0
        done[idx] = over
        self.agent[idx], self.mask[idx] = agent, mask
        self.over[idx] = over
        return {"reward": reward, "done": done, "played_column": played, "opponent_column": opp_col}


# --------------------------------------------------------------------------- the TorchRL env
class ConnectFourEnv(EnvBase):
    """Connect Four vs the ESPER opponent as a batched, stateful TorchRL env.

    Rules, observation layout, the illegal-move rule and the opponent are described in the
    module docstring. Keys: ``observation`` float32 ``[*B, 84]`` (``[*B, 2, 6, 7]`` with
    ``flatten_observation=False``), ``action_mask`` bool ``[*B, 7]``, ``action`` one-hot
    ``[*B, 7]``, ``reward`` float32 ``[*B, 1]``, ``done`` / ``terminated`` / ``truncated``
    bool ``[*B, 1]`` (a game never truncates: it ends within 21 agent moves), and in
    ``"next"`` the diagnostics ``played_column`` / ``opponent_column`` int64 ``[*B]``.

    Args:
        batch_size: ``()`` for one board, ``[N]`` for N boards stepped together.

    Keyword Args:
        opponent: the opponent (default: a fresh :class:`ESPEROpponent` on the default solver).
        solver: solver for the default opponent (ignored when ``opponent`` is given).
        flatten_observation: ``[84]`` (default) or ``[2, 6, 7]`` observations.
        seed: seeds the opponent's deviation draws.
        device: torch device of the outputs.

    Example:
        >>> env = ConnectFourEnv(batch_size=[4], seed=0)
        >>> td = env.reset()
        >>> td["observation"].shape, td["action_mask"].shape
        (torch.Size([4, 84]), torch.Size([4, 7]))
        >>> td = env.rand_action(td)
        >>> td = env.step(td)
    """

    def __init__(self, batch_size=(), *, opponent: ESPEROpponent | Callable | None = None,
                 solver: ConnectFourSolver | None = None, flatten_observation: bool = True,
                 seed: int | None = None, device=None):
        batch_size = torch.Size(batch_size)
        if len(batch_size) > 1:
            raise ValueError(f"batch_size must be () or [N], got {tuple(batch_size)}")
        super().__init__(batch_size=batch_size, device=device)
        self.flatten_observation = flatten_observation
        if opponent is None:
            opponent = ESPEROpponent(solver, seed=seed)
        self.game = ConnectFourGame(max(batch_size.numel(), 1), opponent)
        obs_shape = (OBS_DIM,) if flatten_observation else OBS_SHAPE
        B = batch_size
        self.observation_spec = Composite(
            observation=Bounded(0.0, 1.0, shape=(*B, *obs_shape), dtype=torch.float32, device=device),
            action_mask=Binary(n=N_ACTIONS, shape=(*B, N_ACTIONS), dtype=torch.bool, device=device),
            played_column=Categorical(WIDTH, shape=B, dtype=torch.int64, device=device),
            opponent_column=Bounded(-1, WIDTH - 1, shape=B, dtype=torch.int64, device=device),
            shape=B,
        )
        self.action_spec = OneHot(N_ACTIONS, shape=(*B, N_ACTIONS), device=device)
        self.reward_spec = Unbounded(shape=(*B, 1), dtype=torch.float32, device=device)
        flag = Categorical(2, shape=(*B, 1), dtype=torch.bool, device=device)
        self.full_done_spec = Composite(done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=B)
        if seed is not None:
            self.set_seed(seed)

    # --- helpers
    def _out(self, values: dict[str, np.ndarray]) -> TensorDict:
        obs = encode_observation(self.game.agent, self.game.mask, flatten=self.flatten_observation)
        out = {"observation": torch.from_numpy(obs), "action_mask": torch.from_numpy(self.game.legal())}
        # copies: the game keeps mutating its own arrays (e.g. ``over`` on reset)
        out.update({k: torch.tensor(v) for k, v in values.items()})
        return TensorDict(out, batch_size=[self.game.n], device=self.device).reshape(self.batch_size)

    def _set_seed(self, seed: int | None) -> None:
        if hasattr(self.game.opponent, "set_seed"):
            self.game.opponent.set_seed(seed)

    # --- EnvBase API
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        which = None
        if tensordict is not None and "_reset" in tensordict.keys():
            which = tensordict.get("_reset").reshape(self.game.n).cpu().numpy()
        self.game.reset(which)
        n = self.game.n
        flag = np.zeros((n, 1), dtype=bool)
        return self._out({"played_column": np.zeros(n, np.int64), "opponent_column": np.full(n, -1),
                          "done": flag, "terminated": flag, "truncated": flag})

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").reshape(self.game.n, -1)
        if action.shape[-1] != N_ACTIONS:
            raise ValueError(f"action must be one-hot over {N_ACTIONS} columns, got shape "
                             f"{tuple(tensordict.get('action').shape)}")
        hot = action != 0
        bad = torch.nonzero((hot.sum(-1) != 1) | ((action != 0) & (action != 1)).any(-1)).flatten()
        if len(bad):
            raise ValueError(f"action must be one-hot over {N_ACTIONS} columns (exactly one 1) on "
                             f"board(s) {bad.tolist()}: {action[bad].tolist()}")
        res = self.game.step(hot.int().argmax(-1).cpu().numpy())
        done = res["done"][:, None]
        return self._out({"reward": res["reward"][:, None], "done": done, "terminated": done.copy(),
                          "truncated": np.zeros_like(done), "played_column": res["played_column"],
                          "opponent_column": res["opponent_column"]})
