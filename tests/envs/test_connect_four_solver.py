"""The exact Connect Four solver: known values, a brute-force cross-check, the cache, the heuristic."""
from __future__ import annotations

import functools

import numpy as np
import pytest

from torchrl_lpt.envs.connect_four import solver as S
from torchrl_lpt.envs.connect_four.solver import (
    ILLEGAL,
    ConnectFourSolver,
    mirror,
    parse_pons,
    play_moves,
)


@pytest.fixture(scope="module")
def solver():
    return ConnectFourSolver(cache_dir=False, tt_log2=18)


def _legal(scores):
    return [c for c in range(7) if scores[c] != ILLEGAL]


def test_pons_published_scores(solver):
    # blog.gamesolver.org, part 2 ("Benchmarking solvers"): "4455" scores 18 (the player to move
    # wins with its 4th stone, in column 3 or 6), "44455554221" scores -15 (the opponent wins
    # with its 7th stone whatever the player to move does)
    cur, mask, _ = parse_pons("4455")
    scores = solver.best_scores(cur, mask)
    assert scores.max() == 18 and [c for c in range(7) if scores[c] == 18] == [2, 5]
    assert solver.best_column(cur, mask) == 2 and solver.score(cur, mask) == 18
    cur, mask, _ = parse_pons("44455554221")
    assert solver.column_scores(cur, mask).tolist() == [-15] * 7


# Mid-game positions found by seeded random play (ply 24, the first player to move):
# in the first it can win at once in column 4 only; in the second it must block column 0.
WIN_NOW = [int(c) for c in "431551021533236150266055"]
MUST_BLOCK = [int(c) for c in "063534451142645543004050"]


def test_immediate_win_forced_block_and_double_threat(solver):
    cur, mask, moves = play_moves(WIN_NOW)
    scores = solver.column_scores(cur, mask)
    assert scores[4] == (43 - moves) // 2 == 9 and scores.argmax() == 4 and (np.delete(scores, 4) < 9).all()
    cur, mask, moves = play_moves(MUST_BLOCK)
    scores = solver.column_scores(cur, mask)
    lose_now = -((42 - moves) // 2)  # the opponent's next stone wins
    assert scores[0] > lose_now and all(scores[c] in (lose_now, ILLEGAL) for c in range(1, 7))
    # the other player has an open three on the bottom row (columns 2-4, both ends free):
    # whatever the player to move does, it loses to the other's 4th stone
    cur, mask, _ = play_moves([2, 2, 3, 3, 4])
    assert solver.column_scores(cur, mask).tolist() == [-18] * 7


# The drawn full board of test_connect_four_env.py; 12 stones before its end the position is
# still a draw (checked by :func:`_brute_force`), 13 stones before it the player to move wins.
DRAW_SEQUENCE = [int(c) for c in "555054466351352123041430222100021613443666"]


def test_draw_and_win_positions(solver):
    cur, mask, _ = play_moves(DRAW_SEQUENCE[:-12])
    assert solver.score(cur, mask) == 0 and solver.column_scores(cur, mask).max() == 0
    cur, mask, _ = play_moves(DRAW_SEQUENCE[:-13])
    assert solver.score(cur, mask) == 1  # wins with its last (21st) stone


def _brute_force(cur: int, mask: int, moves: int) -> int:
    """Pons' score by plain negamax over every move (no pruning, no table)."""
    @functools.lru_cache(maxsize=None)
    def negamax(cur, mask, moves):
        if moves == 42:
            return 0
        best = -100
        for c in range(7):
            if mask & int(S.TOP_MASKS[c]):
                continue
            mv = (mask + int(S.BOTTOM_MASK)) & int(S.COLUMN_MASKS[c])
            if S.has_four(np.uint64(cur | mv)):
                return (43 - moves) // 2
            best = max(best, -negamax(cur ^ mask, mask | mv, moves + 1))
        return best

    return negamax(cur, mask, moves)


def _random_position(rng, ply):
    """A position after ``ply`` uniformly random moves in which nobody has won."""
    while True:
        cur = mask = 0
        for _ in range(ply):
            legal = [c for c in range(7) if not mask & int(S.TOP_MASKS[c])]
            cur, mask, _ = play_moves([int(rng.choice(legal))], cur, mask)
            if S.has_four(np.uint64(cur ^ mask)):
                break
        else:
            return cur, mask


def test_matches_brute_force_on_late_positions(solver):
    rng = np.random.default_rng(0)
    for ply in (30, 32, 33, 34, 35, 36):
        cur, mask = _random_position(rng, ply)
        scores = solver.column_scores(cur, mask)
        for c in _legal(scores):
            mv = (mask + int(S.BOTTOM_MASK)) & int(S.COLUMN_MASKS[c])
            if S.has_four(np.uint64(cur | mv)):
                expected = (43 - ply) // 2
            elif ply + 1 == 42:
                expected = 0
            else:
                expected = -_brute_force(cur ^ mask, mask | mv, ply + 1)
            assert scores[c] == expected, (ply, c)


def test_best_scores_agree_with_exact_scores(solver):
    rng = np.random.default_rng(1)
    for ply in (14, 16, 18, 20, 22, 24):
        cur, mask = _random_position(rng, ply)
        exact = solver.column_scores(cur, mask)
        fresh = ConnectFourSolver(cache_dir=False, tt_log2=16)
        best = fresh.best_scores(cur, mask)
        assert (best == best.max()).tolist() == (exact == exact.max()).tolist() and best.max() == exact.max()
        assert all(best[c] < exact.max() for c in _legal(exact) if exact[c] < exact.max())
        assert fresh.best_column(cur, mask) == int(np.argmax(exact))  # first best, exact at these plies


def test_mirror_symmetry(solver):
    cur, mask = _random_position(np.random.default_rng(2), 16)
    scores = solver.column_scores(cur, mask)
    assert solver.column_scores(mirror(cur), mirror(mask)).tolist() == scores[::-1].tolist()


def test_cache_persists_and_is_reused(tmp_path):
    cur, mask, _ = play_moves([3, 3, 3, 3, 2, 4, 2, 4, 5, 1, 1, 5, 0, 0])
    first = ConnectFourSolver(cache_dir=tmp_path, tt_log2=16)
    scores = first.column_scores(cur, mask)
    assert first.solved == 1
    first.save()
    assert [p.name for p in tmp_path.iterdir()] == [S.CACHE_FILE]  # no temporary file left behind
    second = ConnectFourSolver(cache_dir=tmp_path, tt_log2=16)
    assert second.column_scores(cur, mask).tolist() == scores.tolist()
    assert second.column_scores(mirror(cur), mirror(mask)).tolist() == scores[::-1].tolist()
    assert second.solved == 0 and second.nodes == 0  # answered from the file
    # a corrupt file is ignored with a warning, never trusted
    (tmp_path / S.CACHE_FILE).write_bytes(b"not an npz")
    with pytest.warns(UserWarning, match="unreadable Connect Four cache"):
        third = ConnectFourSolver(cache_dir=tmp_path, tt_log2=16)
    assert len(third) == 1  # only the built-in empty board


def test_node_budget_gives_up_cleanly():
    solver = ConnectFourSolver(cache_dir=False, tt_log2=16)
    cur, mask = _random_position(np.random.default_rng(3), 14)
    assert solver.column_scores(cur, mask, max_nodes=100) is None
    assert len(solver) == 1 and not solver._tt.any()  # nothing half-searched kept
    exact = ConnectFourSolver(cache_dir=False, tt_log2=16).column_scores(cur, mask)
    assert solver.column_scores(cur, mask, max_nodes=10**9).tolist() == exact.tolist()


def test_heuristic_takes_wins_and_blocks():
    solver = ConnectFourSolver(cache_dir=False, exact_from_ply=42)
    cur, mask, _ = play_moves(WIN_NOW)
    assert solver.move_scores(cur, mask)[1] is False and solver.best_column(cur, mask) == 4
    cur, mask, _ = play_moves(MUST_BLOCK)
    assert solver.best_column(cur, mask) == 0 and solver.heuristic_scores(cur, mask)[1:].max() < -1000
    cur, mask, _ = play_moves([2, 0, 2, 1, 2])  # the opening: block the three in column 2
    assert solver.best_column(cur, mask) == 2
    scores, exact = solver.move_scores(0, 0)  # the empty board is exact: Pons' known values
    assert exact and scores.tolist() == [-2, -1, 0, 1, 0, -1, -2] and solver.best_column(0, 0) == 3


def test_invalid_positions_raise_naming_them(solver):
    with pytest.raises(ValueError, match="not a valid position"):
        solver.column_scores(1 << 1, 1 << 1)  # a stone floating above an empty cell
    with pytest.raises(ValueError, match="already over"):
        cur, mask, _ = play_moves([0, 1, 0, 1, 0, 1, 0])
        solver.column_scores(cur, mask)
    with pytest.raises(ValueError, match="move 0: column must be in 0..6, got 7"):
        play_moves([7])
    with pytest.raises(ValueError, match="exact_from_ply"):
        ConnectFourSolver(cache_dir=False, exact_from_ply=43)


@pytest.mark.slow
def test_empty_board_scores_from_scratch():
    # Pons' published first-move scores, solved here without the built-in table: hours on a CPU
    solver = ConnectFourSolver(cache_dir=False, tt_log2=24)
    scores = S._column_scores(np.uint64(0), np.uint64(0), 0, solver._tt, solver._order, solver._scores,
                              solver._counter)
    assert scores.tolist() == [-2, -1, 0, 1, 0, -1, -2]
