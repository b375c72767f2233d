"""Connect Four rules, observation layout, the ESPER illegal-move rule and the TorchRL env."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_lpt.envs.connect_four import (
    OBS_DIM,
    ConnectFourEnv,
    ConnectFourGame,
    decode_observation,
    encode_observation,
    legal_columns,
    remap_illegal,
)
from torchrl_lpt.envs.connect_four.solver import ConnectFourSolver, has_four_each, play_moves

# A full board without any four in a row (found by a seeded random search; 0-indexed columns,
# agent on even plies): the game is a draw after the opponent's 21st stone.
DRAW_SEQUENCE = [int(c) for c in "555054466351352123041430222100021613443666"]


def play(agent_cols, opp_cols):
    """One board, scripted on both sides; returns the list of step results."""
    replies = iter(opp_cols)
    game = ConnectFourGame(1, opponent=lambda cur, mask: np.array([next(replies) for _ in cur]))
    out = []
    for c in agent_cols:
        out.append(game.step(np.array([c])))
        if out[-1]["done"][0]:
            break
    return game, out


@pytest.mark.parametrize("agent_cols, opp_cols, last", [
    ([0, 1, 2, 3], [0, 1, 2], "horizontal"),
    ([4, 4, 4, 4], [5, 5, 5], "vertical"),
    # rising diagonal (0,0) (1,1) (2,2) (3,3): supports put below by both sides
    ([0, 1, 2, 2, 3, 3], [1, 2, 3, 3, 6], "diagonal up"),
    # falling diagonal (3,0) (2,1) (1,2) (0,3)
    ([3, 2, 1, 1, 0, 0], [2, 1, 0, 0, 6], "diagonal down"),
])
def test_agent_wins_in_every_direction(agent_cols, opp_cols, last):
    game, out = play(agent_cols, opp_cols)
    assert [r["done"][0] for r in out] == [False] * (len(agent_cols) - 1) + [True], last
    assert out[-1]["reward"][0] == 1.0
    assert out[-1]["opponent_column"][0] == -1  # no reply after a winning move
    assert has_four_each(game.agent)[0] and not has_four_each(game.agent ^ game.mask)[0]


def test_opponent_win_gives_minus_one():
    _, out = play([0, 1, 0, 1], [3, 3, 3, 3])
    assert [r["reward"][0] for r in out] == [0.0, 0.0, 0.0, -1.0]
    assert out[-1]["done"][0] and out[-1]["opponent_column"][0] == 3


def test_full_board_without_four_is_a_draw():
    game, out = play(DRAW_SEQUENCE[0::2], DRAW_SEQUENCE[1::2])
    assert len(out) == 21 and out[-1]["done"][0] and not any(r["done"][0] for r in out[:-1])
    assert all(r["reward"][0] == 0.0 for r in out)
    assert int(game.mask[0]).bit_count() == 42 and legal_columns(game.mask).sum() == 0


def test_full_column_is_remapped_to_the_leftmost_open_column():
    # column 0 is filled by both sides (6 stones), then the agent asks for column 0 again
    game, out = play([0, 0, 0, 0], [0, 0, 0, 5])
    assert [r["played_column"][0] for r in out[:3]] == [0, 0, 0]
    assert not legal_columns(game.mask)[0, 0] and out[3]["played_column"][0] == 1
    legal = np.array([[False, False, True, True, True, True, True], [True] * 7])
    assert remap_illegal(np.array([1, 6]), legal).tolist() == [2, 6]


def test_bad_columns_and_moves_after_the_end_raise_naming_the_input():
    game = ConnectFourGame(2, opponent=lambda cur, mask: np.zeros(len(cur), dtype=np.int64))
    with pytest.raises(ValueError, match=r"column out of range 0\.\.6 on board\(s\) \[1\]: \[7\]"):
        game.step(np.array([0, 7]))
    with pytest.raises(ValueError, match=r"board\(s\) \[0\]: \[-1\]"):
        game.step(np.array([-1, 0]))
    with pytest.raises(ValueError, match="expected 2 columns"):
        game.step(np.array([0]))
    with pytest.raises(ValueError, match="integers"):
        game.step(np.array([0.0, 1.0]))
    game, out = play([4, 4, 4, 4], [5, 5, 5])
    assert out[-1]["done"][0]
    with pytest.raises(ValueError, match=r"board\(s\) \[0\] already finished"):
        game.step(np.array([2]))
    with pytest.raises(ValueError, match="move 7: the game is already over"):
        play_moves([4, 5, 4, 5, 4, 5, 4, 0])
    with pytest.raises(ValueError, match="move 6: column 3 is full"):
        play_moves([3] * 7)


def test_observation_layout_and_round_trip():
    cur, mask, _ = play_moves([3, 3, 0])  # agent: (col 3, bottom), (col 0, bottom); opponent: (col 3, row 1)
    agent = np.array([cur ^ mask], dtype=np.uint64)  # the agent moved last: it is not the player to move
    m = np.array([mask], dtype=np.uint64)
    obs = encode_observation(agent, m)
    assert obs.shape == (1, OBS_DIM) and obs.dtype == np.float32 and obs.sum() == 3
    # index = channel * 42 + row_from_top * 7 + col
    assert obs[0, 0 * 42 + 5 * 7 + 3] == 1 and obs[0, 0 * 42 + 5 * 7 + 0] == 1
    assert obs[0, 1 * 42 + 4 * 7 + 3] == 1
    planes = encode_observation(agent, m, flatten=False)
    assert planes.shape == (1, 2, 6, 7) and np.array_equal(planes.reshape(1, -1), obs)
    for x in (obs, planes, torch.from_numpy(obs)):
        a, mm = decode_observation(x)
        assert a.tolist() == agent.tolist() and mm.tolist() == m.tolist()
    with pytest.raises(ValueError, match=r"\[84\] or \[2, 6, 7\]"):
        decode_observation(np.zeros((1, 83)))


def _leftmost(cur, mask):
    return legal_columns(mask).argmax(-1)


@pytest.mark.parametrize("batch_size, flatten", [((), True), ((4,), True), ((3,), False)])
def test_env_specs(batch_size, flatten):
    env = ConnectFourEnv(batch_size, solver=ConnectFourSolver(cache_dir=False), flatten_observation=flatten, seed=0)
    check_env_specs(env)  # a few random moves: opening plies, decided by the fast heuristic
    td = env.reset()
    assert td["observation"].shape == (*batch_size, *((84,) if flatten else (2, 6, 7)))
    assert td["action_mask"].dtype == torch.bool and td["action_mask"].all()
    assert env.action_spec.shape == (*batch_size, 7)


def test_env_rollout_autoresets_and_keeps_final_transitions():
    env = ConnectFourEnv([3], opponent=_leftmost, seed=0)
    # agent always plays column 6; opponent always the leftmost legal column: the agent
    # wins with its 4th stone in column 6 (four vertical), every game lasts 4 steps
    def policy(td):
        td["action"] = torch.nn.functional.one_hot(torch.full((3,), 6), 7).bool()
        return td

    data = env.rollout(10, policy=policy, break_when_any_done=False)
    done = data["next", "done"].squeeze(-1)
    reward = data["next", "reward"].squeeze(-1)
    assert done[:, 3].all() and done[:, 7].all() and done.sum() == 6
    assert (reward[done] == 1).all() and (reward[~done] == 0).all()
    # the final observation is the finished board (4 agent stones), the next step starts empty
    assert data["next", "observation"][:, 3, :42].sum(-1).tolist() == [4.0] * 3
    assert data["observation"][:, 4].sum().item() == 0
    assert data["next", "opponent_column"][:, 3].tolist() == [-1] * 3


def test_env_rejects_non_one_hot_actions():
    env = ConnectFourEnv([2], opponent=_leftmost)
    td = env.reset()
    td["action"] = torch.tensor([[1, 1, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0, 1]], dtype=torch.bool)
    with pytest.raises(ValueError, match=r"one-hot.*board\(s\) \[0\]"):
        env.step(td)
    td["action"] = torch.zeros(2, 8, dtype=torch.bool)
    with pytest.raises(ValueError, match="one-hot over 7 columns"):
        env.step(td)
