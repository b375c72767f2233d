"""Exact Connect Four solver (7 columns x 6 rows) with a persistent cache.

Negamax with alpha-beta pruning over bitboards, a transposition table, threat
based move ordering, pruning of moves that lose at once, and a null-window
binary search on the score -- the approach of Pascal Pons' tutorial
"Solving Connect 4" (blog.gamesolver.org), written from scratch here in numba.

Bitboard layout (shared with :mod:`torchrl_lpt.envs.connect_four`): bit
``col * 7 + row`` is the cell of column ``col`` (0 = left) and row ``row``
(0 = bottom); the seventh bit of each column is a spare that stays empty. A
position is ``(cur, mask)``: ``cur`` holds the stones of the player to move,
``mask`` all stones.

Score convention (Pons'): from the point of view of the player to move, with
perfect play by both sides (win as early, lose as late as possible),

* ``22 - k`` if the player to move wins with its ``k``-th stone (positive),
* ``0`` for a draw,
* ``k - 22`` if the opponent wins with its ``k``-th stone (negative).

The score of column ``c`` is the score of the position *after* playing ``c``,
negated, so the best columns are the ones with the largest score. From the
empty board the seven columns score ``-2, -1, 0, 1, 0, -1, -2``.

Column scores of every solved position are kept in memory and persisted to
``<cache_dir>/column_scores_v1.npz`` (atomic writes; merged with whatever another
process saved meanwhile), so each position is solved once per machine.

Exact solves of opening positions take minutes to hours on a CPU, so
:meth:`ConnectFourSolver.best_column` -- what the opponent and the optimal player
use -- decides plies before ``exact_from_ply`` (default 10) with a depth-limited
search instead; see the class docstring and ``docs/connect_four.md``.
"""
from __future__ import annotations

import atexit
import os
import pathlib
import tempfile
import time
import warnings
import weakref
from typing import Iterable, Sequence

import numpy as np

from ..._extras import require

# no pure-Python path: the search is only fast enough compiled (an opening solve takes minutes in numba)
numba = require("numba", "connect-four", "Connect Four (its solver is compiled with numba)")

WIDTH = 7
HEIGHT = 6
N_CELLS = WIDTH * HEIGHT
ILLEGAL = -128  # column score of a full column
CACHE_ENV_VAR = "TORCHRL_LPT_C4_CACHE"
CACHE_FILE = "column_scores_v1.npz"
DEFAULT_EXACT_FROM_PLY = 10
DEFAULT_HEURISTIC_DEPTH = 8
# Column scores of the empty board, published by Pascal Pons (blog.gamesolver.org, and
# the issue brief); used as a known fact so the first move is exact at no cost.
EMPTY_BOARD_SCORES = np.array([-2, -1, 0, 1, 0, -1, -2], dtype=np.int8)

_U = np.uint64
_ONE = _U(1)
_ZERO = _U(0)
_H1 = _U(HEIGHT + 1)  # shift between neighbouring columns
BOTTOM_MASK = _U(sum(1 << (c * (HEIGHT + 1)) for c in range(WIDTH)))
BOARD_MASK = _U(sum(((1 << HEIGHT) - 1) << (c * (HEIGHT + 1)) for c in range(WIDTH)))
# Centre columns first: they take part in more alignments.
COLUMN_ORDER = np.array([3, 2, 4, 1, 5, 0, 6], dtype=np.int64)
COLUMN_MASKS = np.array(
    [((1 << HEIGHT) - 1) << (c * (HEIGHT + 1)) for c in range(WIDTH)], dtype=np.uint64
)
TOP_MASKS = np.array([1 << (HEIGHT - 1 + c * (HEIGHT + 1)) for c in range(WIDTH)], dtype=np.uint64)



# --------------------------------------------------------------------------- bit tricks
@numba.njit(cache=True, inline="always")
def _popcount(x):
    x = x - ((x >> _U(1)) & _U(0x5555555555555555))
    x = (x & _U(0x3333333333333333)) + ((x >> _U(2)) & _U(0x3333333333333333))
    x = (x + (x >> _U(4))) & _U(0x0F0F0F0F0F0F0F0F)
    return (x * _U(0x0101010101010101)) >> _U(56)


@numba.njit(cache=True)
def winning_cells(stones, mask):
    """Empty cells (playable now or not) that would complete four for ``stones``."""
    # vertical: three stones right below
    r = (stones << _U(1)) & (stones << _U(2)) & (stones << _U(3))
    # horizontal (shift H + 1 bits: one column), diagonal down-right (H), diagonal up-right (H + 2):
    # the empty cell is at either end of three in a row, or in one of the two inner gaps
    for s in (_H1, _U(HEIGHT), _U(HEIGHT + 2)):
        p = (stones << s) & (stones << (_U(2) * s))
        r |= p & (stones << (_U(3) * s))
        r |= p & (stones >> s)
        p = (stones >> s) & (stones >> (_U(2) * s))
        r |= p & (stones << s)
        r |= p & (stones >> (_U(3) * s))
    return r & (BOARD_MASK ^ mask)


@numba.njit(cache=True, inline="always")
def _possible(mask):
    """The cell each non-full column would receive, as one bitboard."""
    return (mask + BOTTOM_MASK) & BOARD_MASK


@numba.njit(cache=True)
def has_four(stones):
    """True when ``stones`` contain four in a row (any direction)."""
    for s in (_ONE, _H1, _U(HEIGHT), _U(HEIGHT + 2)):
        m = stones & (stones >> s)
        if m & (m >> (_U(2) * s)):
            return True
    return False


@numba.njit(cache=True)
def has_four_each(stones):
    """bool [N]: :func:`has_four` of each uint64 bitboard of ``stones`` [N] (the env's batch of boards)."""
    out = np.zeros(stones.shape[0], dtype=np.bool_)
    for i in range(stones.shape[0]):
        out[i] = has_four(stones[i])
    return out


@numba.njit(cache=True, inline="always")
def _non_losing_moves(cur, mask):
    """Playable cells that neither let the opponent win at once nor ignore its threat."""
    possible = _possible(mask)
    opp_win = winning_cells(cur ^ mask, mask)
    forced = possible & opp_win
    if forced:
        if forced & (forced - _ONE):  # two threats to block: lost
            return _ZERO
        possible = forced
    return possible & ~(opp_win >> _ONE)  # never play right below an opponent threat


# --------------------------------------------------------------------------- search
# Transposition table: one uint64 per slot, ``key << 8 | flag << 6 | (score + 32)``
# (keys are < 2**49, scores in [-21, 21]); 0 marks an empty slot.
_TT_UPPER = _U(1)
_TT_LOWER = _U(2)
_TT_OFFSET = 32
# counter layout: [nodes searched, node budget (0 = none), aborted flag]
_NODES, _BUDGET, _ABORTED = 0, 1, 2


@numba.njit(cache=True, inline="always")
def _tt_store(tt, key, flag, score):
    tt[key % _U(tt.shape[0])] = (key << _U(8)) | (flag << _U(6)) | _U(score + _TT_OFFSET)


@numba.njit(cache=True)
def _negamax(cur, mask, moves, alpha, beta, tt, order_buf, score_buf, counter):
    """Score of ``(cur, mask)`` clamped to ``[alpha, beta]`` (fail-hard).

    Precondition: the player to move cannot win at once. Returns 0 without
    searching once ``counter[_NODES]`` exceeds a non-zero ``counter[_BUDGET]``
    (and sets ``counter[_ABORTED]``).
    """
    counter[_NODES] += 1
    if counter[_BUDGET] and counter[_NODES] > counter[_BUDGET]:
        counter[_ABORTED] = 1
        return 0
    nxt = _non_losing_moves(cur, mask)
    if nxt == _ZERO:
        return -((N_CELLS - moves) // 2)
    if moves >= N_CELLS - 2:
        return 0
    lo = -((N_CELLS - 2 - moves) // 2)  # the opponent cannot win with its next stone
    if alpha < lo:
        alpha = lo
        if alpha >= beta:
            return alpha
    hi = (N_CELLS - 1 - moves) // 2  # we cannot win with our next stone
    key = cur + mask
    entry = tt[key % _U(tt.shape[0])]
    if entry >> _U(8) == key and entry != _ZERO:
        v = np.int64(entry & _U(63)) - _TT_OFFSET
        if (entry >> _U(6)) & _U(3) == _TT_UPPER:
            if v < hi:
                hi = v
        elif v > alpha:
            alpha = v
            if alpha >= beta:
                return alpha
    if beta > hi:
        beta = hi
        if alpha >= beta:
            return beta

    # order candidate moves by how many winning cells they create (ties: centre first)
    n = 0
    for i in range(WIDTH):
        mv = nxt & COLUMN_MASKS[COLUMN_ORDER[i]]
        if mv:
            sc = np.int64(_popcount(winning_cells(cur | mv, mask)))
            j = n
            while j > 0 and score_buf[moves, j - 1] < sc:
                order_buf[moves, j] = order_buf[moves, j - 1]
                score_buf[moves, j] = score_buf[moves, j - 1]
                j -= 1
            order_buf[moves, j] = mv
            score_buf[moves, j] = sc
            n += 1

    for i in range(n):
        mv = order_buf[moves, i]
        # after the move the opponent is to play: its stones are cur ^ mask
        s = -_negamax(cur ^ mask, mask | mv, moves + 1, -beta, -alpha, tt, order_buf, score_buf, counter)
        if counter[_ABORTED]:
            return 0
        if s >= beta:
            _tt_store(tt, key, _TT_LOWER, s)
            return s
        if s > alpha:
            alpha = s
    _tt_store(tt, key, _TT_UPPER, alpha)
    return alpha


@numba.njit(cache=True)
def _solve(cur, mask, moves, tt, order_buf, score_buf, counter):
    """Exact score of a non-final position, by null-window searches (binary search on the score)."""
    if winning_cells(cur, mask) & _possible(mask):
        return (N_CELLS + 1 - moves) // 2
    lo = -((N_CELLS - moves) // 2)
    hi = (N_CELLS + 1 - moves) // 2
    while lo < hi and not counter[_ABORTED]:
        med = lo + (hi - lo) // 2
        # probe close to 0 first: most positions are decided by a small margin
        if med <= 0 and -((-lo) // 2) < med:  # lo / 2 rounded towards zero
            med = -((-lo) // 2)
        elif med >= 0 and hi // 2 > med:
            med = hi // 2
        r = _negamax(cur, mask, moves, med, med + 1, tt, order_buf, score_buf, counter)
        if r <= med:
            hi = r
        else:
            lo = r
    return lo


@numba.njit(cache=True)
def _column_scores(cur, mask, moves, tt, order_buf, score_buf, counter):
    """int8 [7] exact score of every column (``ILLEGAL`` for full ones)."""
    out = np.full(WIDTH, ILLEGAL, dtype=np.int8)
    win = winning_cells(cur, mask)
    for c in range(WIDTH):
        if mask & TOP_MASKS[c]:
            continue
        mv = (mask + BOTTOM_MASK) & COLUMN_MASKS[c]
        if win & mv:
            out[c] = (N_CELLS + 1 - moves) // 2
        elif moves + 1 == N_CELLS:
            out[c] = 0
        else:
            out[c] = -_solve(cur ^ mask, mask | mv, moves + 1, tt, order_buf, score_buf, counter)
    return out


@numba.njit(cache=True)
def _child_score_test(cur, mask, moves, c, target, tt, order_buf, score_buf, counter):
    """Whether column ``c`` scores at least ``target`` for the player to move, and a bound.

    Returns ``(ok, bound)``: ``ok`` True means ``score_c >= target`` and ``bound`` is a lower
    bound on it (>= target); ``ok`` False means ``score_c < target`` and ``bound`` an upper
    bound (< target). One null-window search of the child.
    """
    mv = (mask + BOTTOM_MASK) & COLUMN_MASKS[c]
    if winning_cells(cur, mask) & mv:
        s = (N_CELLS + 1 - moves) // 2
        return s >= target, s
    if moves + 1 == N_CELLS:
        return 0 >= target, 0
    ccur, cmask = cur ^ mask, mask | mv
    if winning_cells(ccur, cmask) & _possible(cmask):  # the reply wins at once
        s = -((N_CELLS - moves) // 2)
        return s >= target, s
    # score_c >= target  <=>  score(child) <= -target: null window just above -target
    r = _negamax(ccur, cmask, moves + 1, -target, -target + 1, tt, order_buf, score_buf, counter)
    if r <= -target:
        return True, -r
    return False, -r


@numba.njit(cache=True)
def _best_scores(cur, mask, moves, tt, order_buf, score_buf, counter):
    """int8 [7]: the exact best score ``v`` on every optimal column, an upper bound ``< v`` elsewhere.

    One exact solve of the position, then one null-window search per column ("does it
    reach ``v``?"): 2-4x cheaper than :func:`_column_scores` on mid-game positions, far
    cheaper when a quick win exists, because a weaker column needs only a refutation.
    """
    out = np.full(WIDTH, ILLEGAL, dtype=np.int8)
    v = _solve(cur, mask, moves, tt, order_buf, score_buf, counter)
    for c in range(WIDTH):
        if not mask & TOP_MASKS[c]:
            ok, bound = _child_score_test(cur, mask, moves, c, v, tt, order_buf, score_buf, counter)
            out[c] = v if ok else bound
    return out


# --------------------------------------------------------------------------- opening heuristic
_H_WIN = 1000  # heuristic value of a win (+ remaining cells, so faster wins score higher)
H_ILLEGAL = -(1 << 40)  # heuristic score of a full column: below every legal column's
# rows (0 = bottom) where a threat is worth more: odd threats (rows 0, 2, 4) help the first
# player, even threats (rows 1, 3, 5) the second (Allis' zugzwang / parity rule)
_ODD_ROWS = _U(sum(0b010101 << (c * (HEIGHT + 1)) for c in range(WIDTH)))
_EVEN_ROWS = _U(sum(0b101010 << (c * (HEIGHT + 1)) for c in range(WIDTH)))
_CENTRE = COLUMN_MASKS[3]


@numba.njit(cache=True)
def _evaluate(cur, mask, moves):
    """Static value of a quiet position for the player to move (no immediate wins)."""
    opp = cur ^ mask
    mine_t = winning_cells(cur, mask)
    opp_t = winning_cells(opp, mask)
    first = moves % 2 == 0  # the player to move is the first player
    good_mine = _ODD_ROWS if first else _EVEN_ROWS
    good_opp = _EVEN_ROWS if first else _ODD_ROWS
    h = 3 * (np.int64(_popcount(mine_t & good_mine)) - np.int64(_popcount(opp_t & good_opp)))
    h += np.int64(_popcount(mine_t & ~good_mine)) - np.int64(_popcount(opp_t & ~good_opp))
    h += np.int64(_popcount(cur & _CENTRE)) - np.int64(_popcount(opp & _CENTRE))
    return h


@numba.njit(cache=True)
def _heuristic_negamax(cur, mask, moves, depth, alpha, beta, order_buf, score_buf, counter):
    """Depth-limited negamax with exact tactics (wins, forced blocks) and :func:`_evaluate` at the horizon."""
    counter[_NODES] += 1
    if winning_cells(cur, mask) & _possible(mask):
        return _H_WIN + (N_CELLS + 1 - moves)
    nxt = _non_losing_moves(cur, mask)
    if nxt == _ZERO:
        return -(_H_WIN + (N_CELLS - moves))
    if moves >= N_CELLS - 2:
        return 0
    if depth == 0:
        return _evaluate(cur, mask, moves)
    n = 0
    for i in range(WIDTH):
        mv = nxt & COLUMN_MASKS[COLUMN_ORDER[i]]
        if mv:
            sc = np.int64(_popcount(winning_cells(cur | mv, mask)))
            j = n
            while j > 0 and score_buf[moves, j - 1] < sc:
                order_buf[moves, j] = order_buf[moves, j - 1]
                score_buf[moves, j] = score_buf[moves, j - 1]
                j -= 1
            order_buf[moves, j] = mv
            score_buf[moves, j] = sc
            n += 1
    best = -(_H_WIN + N_CELLS + 1)
    for i in range(n):
        mv = order_buf[moves, i]
        s = -_heuristic_negamax(cur ^ mask, mask | mv, moves + 1, depth - 1, -beta, -alpha,
                                order_buf, score_buf, counter)
        if s > best:
            best = s
        if s > alpha:
            alpha = s
        if alpha >= beta:
            break
    return best


@numba.njit(cache=True)
def _heuristic_scores(cur, mask, moves, depth, order_buf, score_buf, counter):
    """int64 [7] heuristic value of each column (``H_ILLEGAL`` for full ones); larger is better."""
    out = np.full(WIDTH, H_ILLEGAL, dtype=np.int64)
    win = winning_cells(cur, mask)
    for c in range(WIDTH):
        if mask & TOP_MASKS[c]:
            continue
        mv = (mask + BOTTOM_MASK) & COLUMN_MASKS[c]
        if win & mv:
            out[c] = _H_WIN + (N_CELLS + 1 - moves)
        else:
            out[c] = -_heuristic_negamax(cur ^ mask, mask | mv, moves + 1, depth - 1,
                                         -(_H_WIN + N_CELLS + 1), _H_WIN + N_CELLS + 1,
                                         order_buf, score_buf, counter)
    return out


# --------------------------------------------------------------------------- position helpers
def play_moves(columns: Iterable[int], cur: int = 0, mask: int = 0) -> tuple[int, int, int]:
    """Play 0-indexed ``columns`` from ``(cur, mask)``; return ``(cur, mask, moves)``.

    Raises ``ValueError`` naming the offending column for out-of-range columns,
    full columns and moves after a four-in-a-row.
    """
    moves = int(_popcount(_U(mask)))
    for i, c in enumerate(columns):
        c = int(c)
        if not 0 <= c < WIDTH:
            raise ValueError(f"move {i}: column must be in 0..{WIDTH - 1}, got {c}")
        if mask & int(TOP_MASKS[c]):
            raise ValueError(f"move {i}: column {c} is full")
        if has_four(_U(cur ^ mask)):
            raise ValueError(f"move {i}: the game is already over (four in a row), cannot play column {c}")
        mv = (mask + int(BOTTOM_MASK)) & int(COLUMN_MASKS[c])
        cur, mask, moves = cur ^ mask, mask | mv, moves + 1
    return cur, mask, moves


def parse_pons(sequence: str) -> tuple[int, int, int]:
    """Position from Pons' notation: 1-indexed columns, e.g. ``"4455"``."""
    return play_moves(int(ch) - 1 for ch in sequence)


def mirror(bitboard: int) -> int:
    """Bitboard with the columns reversed (left-right mirror)."""
    out = 0
    col = (1 << (HEIGHT + 1)) - 1
    for c in range(WIDTH):
        out |= ((bitboard >> (c * (HEIGHT + 1))) & col) << ((WIDTH - 1 - c) * (HEIGHT + 1))
    return out


# --------------------------------------------------------------------------- solver object
def default_cache_dir() -> pathlib.Path:
    """``$TORCHRL_LPT_C4_CACHE`` if set, else ``~/.cache/torchrl_lpt/connect4``."""
    env = os.environ.get(CACHE_ENV_VAR)
    return pathlib.Path(env) if env else pathlib.Path.home() / ".cache" / "torchrl_lpt" / "connect4"


class ConnectFourSolver:
    """Column scores of Connect Four positions: exact (cached in memory and on disk) or heuristic.

    :meth:`column_scores` is always exact. :meth:`best_column` -- what the
    opponent and the optimal player use -- is exact from ply ``exact_from_ply``
    on (plies counted from the empty board) and, before it, the first best
    column of a ``heuristic_depth``-ply search (exact wins and forced blocks,
    a threat/parity evaluation at the horizon): an exact solve of an opening
    position takes minutes to hours on a CPU (see ``docs/connect_four.md``).
    ``exact_from_ply=0`` makes every decision exact; each position is then
    solved once per machine and read from the cache afterwards. The empty
    board is exact whatever ``exact_from_ply`` is (Pons' published values).

    Args:
        cache_dir: folder of the persistent cache (``None``: :func:`default_cache_dir`;
            ``False``: memory only).

    Keyword Args:
        exact_from_ply: first ply at which :meth:`best_column` solves exactly.
        heuristic_depth: search depth in plies of the opening heuristic.
        tt_log2: the transposition table has about ``2**tt_log2`` slots (8 bytes each; 2**21 = 16 MB).
        autosave_every: write the cache after this many newly solved positions (and at exit).

    Example:
        >>> solver = ConnectFourSolver(cache_dir=False)
        >>> cur, mask, _ = parse_pons("4455")  # Pons' example: wins with the 4th stone
        >>> solver.score(cur, mask), solver.best_column(cur, mask)
        (18, 2)
        >>> solver.column_scores_of([3, 3, 3, 3, 3, 3, 2, 2, 2, 2, 2, 2, 4, 4]).tolist()  # -128: full
        [13, 14, -128, -128, 13, 14, 13]
    """

    def __init__(self, cache_dir: str | os.PathLike | None | bool = None, *,
                 exact_from_ply: int = DEFAULT_EXACT_FROM_PLY, heuristic_depth: int = DEFAULT_HEURISTIC_DEPTH,
                 tt_log2: int = 21, autosave_every: int = 500):
        if not 0 <= exact_from_ply <= N_CELLS:
            raise ValueError(f"exact_from_ply must be in 0..{N_CELLS}, got {exact_from_ply}")
        if heuristic_depth < 1:
            raise ValueError(f"heuristic_depth must be >= 1, got {heuristic_depth}")
        if cache_dir is False:
            self.cache_path = None
        else:
            root = default_cache_dir() if cache_dir in (None, True) else pathlib.Path(cache_dir)
            self.cache_path = root / CACHE_FILE
        self.exact_from_ply = exact_from_ply
        self.heuristic_depth = heuristic_depth
        self.autosave_every = autosave_every
        self._tt = np.zeros(_next_prime(1 << tt_log2), dtype=np.uint64)
        self._order = np.zeros((N_CELLS + 1, WIDTH), dtype=np.uint64)
        self._scores = np.zeros((N_CELLS + 1, WIDTH), dtype=np.int64)
        self._counter = np.zeros(3, dtype=np.int64)
        # canonical key -> int8 [8]: 7 column scores, then 1 if all are exact (else only the best)
        self._table: dict[int, np.ndarray] = {0: np.append(EMPTY_BOARD_SCORES, np.int8(1))}
        self._heuristic: dict[int, np.ndarray] = {}
        self._unsaved = 0
        self.solved = 0  # positions solved exactly by search (cache misses)
        self.search_seconds = 0.0
        if self.cache_path is not None:
            self._table.update(_load_table(self.cache_path))
            ref = weakref.ref(self)
            atexit.register(lambda: (s := ref()) is not None and s.save())

    @property
    def nodes(self) -> int:
        """Search nodes visited so far (exact and heuristic)."""
        return int(self._counter[_NODES])

    def __len__(self) -> int:
        """Number of exactly solved positions held (mirror images count once)."""
        return len(self._table)

    # ----------------------------------------------------------------- exact
    def _lookup(self, cur: int, mask: int, need_exact: bool) -> np.ndarray | None:
        key, mkey = cur + mask, mirror(cur) + mirror(mask)
        hit = self._table.get(min(key, mkey))
        if hit is None or (need_exact and not hit[WIDTH]):
            return None
        return hit[:WIDTH] if key <= mkey else hit[WIDTH - 1::-1].copy()

    def _store(self, cur: int, mask: int, scores: np.ndarray, exact: bool) -> None:
        key, mkey = cur + mask, mirror(cur) + mirror(mask)
        oriented = scores if key <= mkey else scores[::-1]
        self._table[min(key, mkey)] = np.append(oriented, np.int8(exact)).astype(np.int8)
        self._unsaved += 1
        if self.cache_path is not None and self._unsaved >= self.autosave_every:
            self.save()

    def _search(self, fn, cur: int, mask: int, max_nodes: int | None) -> np.ndarray | None:
        moves = _check_position(cur, mask)
        self._counter[_BUDGET] = self.nodes + max_nodes if max_nodes else 0
        t0 = time.perf_counter()
        scores = fn(_U(cur), _U(mask), moves, self._tt, self._order, self._scores, self._counter)
        self.search_seconds += time.perf_counter() - t0
        self._counter[_BUDGET] = 0
        if self._counter[_ABORTED]:
            # entries written after the budget ran out are not bounds: drop them all
            self._counter[_ABORTED] = 0
            self._tt[:] = 0
            return None
        self.solved += 1
        return scores

    def column_scores(self, cur: int, mask: int, *, max_nodes: int | None = None) -> np.ndarray | None:
        """int8 [7] exact score of each column for the player to move (``ILLEGAL`` = full column).

        ``cur``: bitboard of the stones of the player to move; ``mask``: all stones.
        With ``max_nodes``, give up (return ``None``) once the search visits that many nodes.
        """
        cur, mask = int(cur), int(mask)
        hit = self._lookup(cur, mask, need_exact=True)
        if hit is not None:
            return hit
        scores = self._search(_column_scores, cur, mask, max_nodes)
        if scores is not None:
            self._store(cur, mask, scores, exact=True)
        return scores

    def best_scores(self, cur: int, mask: int, *, max_nodes: int | None = None) -> np.ndarray | None:
        """int8 [7]: the exact best score on every optimal column, an upper bound below it elsewhere.

        Enough to pick the first best column, and 2-5x cheaper than :meth:`column_scores`
        (weaker columns only need a refutation). ``ILLEGAL`` marks full columns.
        """
        cur, mask = int(cur), int(mask)
        hit = self._lookup(cur, mask, need_exact=False)
        if hit is not None:
            return hit
        scores = self._search(_best_scores, cur, mask, max_nodes)
        if scores is not None:
            self._store(cur, mask, scores, exact=False)
        return scores

    def column_scores_of(self, columns: Sequence[int]) -> np.ndarray:
        """Exact column scores after playing the 0-indexed ``columns`` from the empty board."""
        cur, mask, _ = play_moves(columns)
        return self.column_scores(cur, mask)

    def score(self, cur: int, mask: int) -> int:
        """Exact score of the position for the player to move."""
        return int(self.best_scores(cur, mask).max())

    # ----------------------------------------------------------------- decisions
    def heuristic_scores(self, cur: int, mask: int) -> np.ndarray:
        """int64 [7] value of each column by the depth-limited opening search (larger is better)."""
        cur, mask = int(cur), int(mask)
        key = cur + mask
        hit = self._heuristic.get(key)
        if hit is None:
            moves = _check_position(cur, mask)
            self._counter[_BUDGET] = 0
            hit = _heuristic_scores(_U(cur), _U(mask), moves, self.heuristic_depth,
                                    self._order, self._scores, self._counter)
            self._heuristic[key] = hit
        return hit

    def move_scores(self, cur: int, mask: int) -> tuple[np.ndarray, bool]:
        """The scores :meth:`best_column` maximises, and whether they come from the exact solver.

        Exact (:meth:`best_scores`) from ply ``exact_from_ply`` on and on the empty board,
        :meth:`heuristic_scores` before.
        """
        moves = int(mask).bit_count()
        if moves >= self.exact_from_ply or moves == 0:
            return self.best_scores(cur, mask), True
        return self.heuristic_scores(cur, mask), False

    def best_column(self, cur: int, mask: int) -> int:
        """First (leftmost) column of maximal score for the player to move."""
        return int(np.argmax(self.move_scores(cur, mask)[0]))

    # ----------------------------------------------------------------- persistence
    def save(self) -> None:
        """Merge the exactly solved positions into the cache file (atomic replace)."""
        if self.cache_path is None or not self._unsaved:
            return
        self.cache_path.parent.mkdir(parents=True, exist_ok=True)
        merged = _load_table(self.cache_path)  # keep what other processes saved meanwhile
        for key, entry in self._table.items():  # an exact entry wins over a best-only one
            if key not in merged or entry[WIDTH] >= merged[key][WIDTH]:
                merged[key] = entry
        keys = np.fromiter(merged.keys(), dtype=np.uint64, count=len(merged))
        entries = np.stack(list(merged.values())).astype(np.int8)
        fd, tmp = tempfile.mkstemp(dir=self.cache_path.parent, suffix=".npz.tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, keys=keys, scores=entries[:, :WIDTH], exact=entries[:, WIDTH].astype(bool))
            os.replace(tmp, self.cache_path)
        except BaseException:
            pathlib.Path(tmp).unlink(missing_ok=True)
            raise
        self._table = merged
        self._unsaved = 0

    def build_opening_book(self, max_ply: int, *, progress: bool = False) -> int:
        """Solve exactly every position reachable in at most ``max_ply`` plies (mirror images once).

        Returns the number of positions. Each lands in the cache, so a book is built once per
        machine; with it, ``exact_from_ply=0`` costs nothing extra up to ``max_ply``. Expect
        hours for ``max_ply <= 4`` on a CPU.
        """
        frontier = {(0, 0)}
        total = 0
        for ply in range(max_ply + 1):
            nxt = set()
            for cur, mask in sorted(frontier):
                t0 = time.perf_counter()
                scores = self.column_scores(cur, mask)
                total += 1
                if progress:
                    print(f"ply {ply} key {cur + mask:#x}: {scores.tolist()} "
                          f"({time.perf_counter() - t0:.1f}s)", flush=True)
                if ply == max_ply:
                    continue
                for c in range(WIDTH):
                    if scores[c] != ILLEGAL and not _wins_now(cur, mask, c) and ply + 1 < N_CELLS:
                        ncur, nmask, _ = play_moves([c], cur, mask)
                        nxt.add(_canonical(ncur, nmask))
            frontier = nxt
        self.save()
        return total


def _check_position(cur: int, mask: int) -> int:
    """Number of stones of a valid, unfinished position; ``ValueError`` naming it otherwise."""
    if cur & ~mask or mask & ~int(BOARD_MASK) or (mask + int(BOTTOM_MASK)) & int(BOARD_MASK) & mask:
        raise ValueError(f"not a valid position: cur={cur:#x}, mask={mask:#x} (cur must be a subset "
                         f"of mask, and each column of mask filled from the bottom)")
    moves = mask.bit_count()
    if moves >= N_CELLS or has_four(_U(cur ^ mask)) or has_four(_U(cur)):
        raise ValueError(f"position cur={cur:#x}, mask={mask:#x} is already over; nothing to solve")
    return moves


def _canonical(cur: int, mask: int) -> tuple[int, int]:
    """The position or its mirror image, whichever has the smaller key."""
    mcur, mmask = mirror(cur), mirror(mask)
    return (cur, mask) if cur + mask <= mcur + mmask else (mcur, mmask)


def _wins_now(cur: int, mask: int, col: int) -> bool:
    mv = (mask + int(BOTTOM_MASK)) & int(COLUMN_MASKS[col])
    return bool(int(winning_cells(_U(cur), _U(mask))) & mv)


def _load_table(path: pathlib.Path) -> dict[int, np.ndarray]:
    """Cache file -> {canonical key: int8 [8]}; an unreadable file is ignored with a warning."""
    if not path.exists():
        return {}
    try:
        with np.load(path) as data:
            keys, scores, exact = data["keys"], data["scores"], data["exact"]
        if scores.shape != (len(keys), WIDTH) or exact.shape != (len(keys),):
            raise ValueError(f"shapes keys {keys.shape}, scores {scores.shape}, exact {exact.shape}")
    except (OSError, ValueError, KeyError, EOFError) as err:  # a corrupt cache is rebuilt, not fatal
        warnings.warn(f"ignoring unreadable Connect Four cache {path}: {err}")
        return {}
    entries = np.concatenate([scores.astype(np.int8), exact.astype(np.int8)[:, None]], axis=1)
    return dict(zip(keys.tolist(), entries))


def _next_prime(n: int) -> int:
    def is_prime(m):
        if m < 2 or m % 2 == 0:
            return m == 2
        i = 3
        while i * i <= m:
            if m % i == 0:
                return False
            i += 2
        return True

    while not is_prime(n):
        n += 1
    return n
