"""Reference scores and the D4RL normalised score.

``normalized_score`` is the one place the normalisation is written:
``100 * (R - ref_min) / (ref_max - ref_min)``, with ``ref_min`` the mean return
of a random policy and ``ref_max`` that of an expert, on the evaluation env.

Two sources of references:

* our generated datasets carry their own, measured on their own evaluation env
  by :func:`torchrl_lpt.generators.reference_scores` (``ref_min_score`` / ``ref_max_score`` in the
  Minari metadata, the keys ``minari.get_normalized_score`` reads);
* :data:`D4RL_REF_SCORES` carries the published values of D4RL
  (``d4rl/infos.py``, ``REF_MIN_SCORE`` / ``REF_MAX_SCORE``), for users with
  real D4RL data. They do not apply to our regenerated mazes (another
  simulator, controller and reward radius).
"""
from __future__ import annotations

import re

__all__ = [
    "D4RL_REF_SCORES",
    "LPT_RETURN_SCALES",
    "normalized_score",
    "d4rl_reference_scores",
    "lpt_return_scale",
]

# (ref_min, ref_max) from D4RL's infos.py REF_MIN_SCORE / REF_MAX_SCORE. The
# locomotion values are shared by every dataset of an env (random, medium,
# medium-replay, medium-expert, expert); antmaze and kitchen likewise.
D4RL_REF_SCORES: dict[str, tuple[float, float]] = {
    "halfcheetah": (-280.178953, 12135.0),
    "hopper": (-20.272305, 3234.3),
    "walker2d": (1.629008, 4592.3),
    "ant": (-325.6, 3879.7),
    "maze2d-open": (0.01, 20.66),
    "maze2d-umaze": (23.85, 161.86),
    "maze2d-medium": (13.13, 277.39),
    "maze2d-large": (6.7, 273.99),
    "maze2d-open-dense": (11.17817, 27.166538620695782),
    "maze2d-umaze-dense": (68.537689, 193.66285642381482),
    "maze2d-medium-dense": (44.264742, 297.4552547777125),
    "maze2d-large-dense": (30.569041, 303.4857382709002),
    "antmaze": (0.0, 1.0),
    "kitchen": (0.0, 4.0),
}

# The return scale of the official LPT configs (scripts/config.py ``scale``):
# the return head models y / scale.
LPT_RETURN_SCALES: dict[str, float] = {
    "halfcheetah": 1000.0,
    "hopper": 1000.0,
    "walker2d": 1000.0,
    "antmaze": 1.0,
    "maze2d": 100.0,
    "kitchen": 1.0,
}
# Minari's names of those families (D4RL/pointmaze/... is D4RL's maze2d).
_FAMILY_ALIASES = {"pointmaze": "maze2d"}


def normalized_score(returns, ref_min: float, ref_max: float):
    """D4RL's normalised score, ``100 * (R - ref_min) / (ref_max - ref_min)``.

    Args:
        returns: a float, numpy array or torch tensor of undiscounted episode returns.
        ref_min: mean return of a random policy.
        ref_max: mean return of the expert.

    Returns:
        the same type as ``returns``: 0 is random, 100 is expert.
    """
    if not ref_max > ref_min:
        raise ValueError(f"ref_max ({ref_max}) must exceed ref_min ({ref_min})")
    return 100.0 * (returns - ref_min) / (ref_max - ref_min)


def _longest_prefix(name: str, table: dict) -> str | None:
    """The longest key of ``table`` that is ``name`` or a '-'-separated prefix of it."""
    base = re.sub(r"-v\d+$", "", name.rsplit("/", 1)[-1].lower())
    matches = [k for k in table if base == k or base.startswith(k + "-")]
    return max(matches, key=len) if matches else None


def d4rl_reference_scores(name: str) -> tuple[float, float]:
    """Published D4RL ``(ref_min, ref_max)`` for a D4RL env name.

    Args:
        name: e.g. ``"hopper-medium-replay-v2"``, ``"maze2d-large-v1"``,
            ``"maze2d-umaze-dense-v1"``, ``"antmaze-umaze-diverse-v2"``, ``"kitchen-mixed-v0"``.
    """
    key = _longest_prefix(name, D4RL_REF_SCORES)
    if key is None:
        raise KeyError(f"no D4RL reference scores for {name!r}; known envs: {sorted(D4RL_REF_SCORES)}")
    return D4RL_REF_SCORES[key]


def lpt_return_scale(name: str) -> float | None:
    """The official LPT return scale for a dataset name (``None`` if its family is unknown).

    ``"maze2d-medium"``, ``"torchrl_lpt/maze2d-medium-v0"``, ``"hopper-medium-v2"``, and Minari ids that name
    the family in their path (``"D4RL/kitchen/mixed-v2"``, ``"D4RL/pointmaze/large-v2"``, ``"mujoco/hopper/medium-v0"``).
    """
    key = _longest_prefix(name, LPT_RETURN_SCALES)
    if key is None:  # a Minari id names the family in its path: D4RL/kitchen/mixed-v2, mujoco/hopper/medium-v0
        parts = [_FAMILY_ALIASES.get(part, part) for part in name.lower().split("/")[:-1]]
        key = next((part for part in reversed(parts) if part in LPT_RETURN_SCALES), None)
    return None if key is None else LPT_RETURN_SCALES[key]
