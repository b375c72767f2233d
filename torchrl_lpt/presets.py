"""Per-task LPT presets: the paper's appendix tables plus the official code's settings.

Each preset is an :class:`LPTConfig`. The architecture and learning rate come
from the paper's appendix tables (``table:gym-train``, ``table:maze2d-train``,
``table:kitchen-train``, ``table:connect4-train``); ``env_target`` (the
planning target ``y``), ``max_timestep`` (the official ``max_len``),
``return_scale`` and the optimiser settings (AdamW, weight decay 1e-4, 10 %
linear warm-up then linear decay, gradient-norm clip 0.25, batch 500 trajectories
sampled by length, 4 latent tokens of the embedding size) come from the official
code (``scripts/config.py`` / ``scripts/train.py`` of the authors' repository).

Use :func:`get_preset` (by task name) or :func:`preset_for` (by dataset id, falling
back to the env family of the dataset's env spec), :func:`fit_horizon` to take the
evaluation horizon from an env spec, and :func:`~torchrl_lpt.config.apply_overrides` for
``key=value`` strings from a command line. Data of your own that matches no task takes the
``"generic"`` preset (see :data:`PRESETS`). Conventions of the fields (``K`` in steps, the
Langevin step ``s``): :mod:`torchrl_lpt.config`.
"""
from __future__ import annotations

import json
from dataclasses import replace

from .config import LPTConfig, apply_overrides

__all__ = ["PRESETS", "PAPER_MODEL", "RETURN_SIGMA", "get_preset", "preset_for", "fit_horizon", "env_spec_fields"]


# The return likelihood's sigma in units of the preset's (official) return scale. 0.1 is the value every
# measured row of docs/results.md trained with (maze2d-umaze, the stitching probe, maze2d-medium, hopper
# medium-replay, Connect Four): in standard deviations of those datasets' returns it is 0.6-1.2, while
# LPTConfig's 1.0 is 6 standard deviations of our hopper returns and the return head learned to ignore z
# there and on Connect Four (docs/results.md, "Hopper medium-replay"; docs/connect_four.md). LPTConfig()
# keeps 1.0 for data normalised by its own spread (return_scale=None on data of no known family: one std).
RETURN_SIGMA = 0.1


def _preset(name, *, n_layers, n_heads, hidden, context_length, lr, env_target, max_timestep, return_scale,
            return_sigma=RETURN_SIGMA, **kw) -> LPTConfig:
    return LPTConfig(name=name, n_layers=n_layers, n_heads=n_heads, hidden=hidden, context_length=context_length,
                     lr=lr, env_target=env_target, max_timestep=max_timestep, return_scale=return_scale,
                     max_episode_steps=max_timestep, return_sigma=return_sigma, **kw)


# Appendix tables (layers, heads, embedding, K, lr) + official env_targets / max_len / scale.
PRESETS: dict[str, LPTConfig] = {
    "halfcheetah": _preset("halfcheetah", n_layers=3, n_heads=1, hidden=128, context_length=32, lr=1e-4,
                           env_target=6000.0, max_timestep=1000, return_scale=1000.0),
    "hopper": _preset("hopper", n_layers=3, n_heads=1, hidden=128, context_length=64, lr=1e-4,
                      env_target=3600.0, max_timestep=1000, return_scale=1000.0),
    "walker2d": _preset("walker2d", n_layers=3, n_heads=1, hidden=128, context_length=64, lr=1e-4,
                        env_target=5000.0, max_timestep=1000, return_scale=1000.0),
    # antmaze-umaze episodes are 700 steps (official max_len), the others 1000
    "antmaze": _preset("antmaze", n_layers=3, n_heads=1, hidden=192, context_length=64, lr=1e-3,
                       env_target=1.0, max_timestep=700, return_scale=1.0),
    # maze2d env_targets are the official values for D4RL's mazes (ref_max 161.86 / 277.39 / 273.99);
    # our regenerated mazes have their own ref_max (see the dataset metadata).
    "maze2d-umaze": _preset("maze2d-umaze", n_layers=1, n_heads=8, hidden=128, context_length=32, lr=1e-3,
                            env_target=165.0, max_timestep=300, return_scale=100.0),
    "maze2d-medium": _preset("maze2d-medium", n_layers=3, n_heads=1, hidden=192, context_length=64, lr=1e-3,
                             env_target=280.0, max_timestep=600, return_scale=100.0),
    "maze2d-large": _preset("maze2d-large", n_layers=4, n_heads=4, hidden=192, context_length=64, lr=2e-4,
                            env_target=275.0, max_timestep=800, return_scale=100.0),
    "kitchen-mixed": _preset("kitchen-mixed", n_layers=4, n_heads=4, hidden=128, context_length=16, lr=1e-3,
                             env_target=4.0, max_timestep=280, return_scale=1.0),
    "kitchen-partial": _preset("kitchen-partial", n_layers=3, n_heads=16, hidden=128, context_length=16, lr=1e-3,
                               env_target=4.0, max_timestep=280, return_scale=1.0),
    # Connect Four: table:connect4-train; a win is +1 (no official target: the best return); at most
    # 21 moves of the agent per game.
    "connect-four": _preset("connect-four", n_layers=3, n_heads=4, hidden=128, context_length=4, lr=1e-3,
                            env_target=1.0, max_timestep=22, return_scale=1.0, action_bound=None),
}
PRESETS["kitchen"] = replace(PRESETS["kitchen-mixed"], name="kitchen")
# Your own maze or locomotion data: the Gym-locomotion table's architecture, target y = the data's best
# return, return normalisation and horizon from the dataset (the scale its metadata names, else the
# returns' mean and std: torchrl_lpt.data.trajectories.return_normalisation; the env spec's horizon).
PRESETS["generic"] = LPTConfig(name="generic", n_layers=3, n_heads=1, hidden=128, context_length=32, lr=1e-4,
                               env_target=None, max_timestep=1000, return_scale=None, max_episode_steps=None)

# Dataset-id fragments -> preset (longest match wins), for preset_for().
_ALIASES = {
    "maze2d-umaze": "maze2d-umaze", "maze2d-medium": "maze2d-medium", "maze2d-large": "maze2d-large",
    "pointmaze/umaze": "maze2d-umaze", "pointmaze/medium": "maze2d-medium", "pointmaze/large": "maze2d-large",
    "halfcheetah": "halfcheetah", "hopper": "hopper", "walker2d": "walker2d", "antmaze": "antmaze",
    "kitchen/mixed": "kitchen-mixed", "kitchen-mixed": "kitchen-mixed", "kitchen/partial": "kitchen-partial",
    "kitchen-partial": "kitchen-partial", "kitchen": "kitchen", "connect-four": "connect-four",
    "connect_four": "connect-four", "connect4": "connect-four",
}
# Env-id fragments (gymnasium / gymnasium-robotics ids, lower case) -> preset, when the dataset id says nothing.
_ENV_FAMILIES = {
    "pointmaze_umaze": "maze2d-umaze", "pointmaze_medium": "maze2d-medium", "pointmaze_large": "maze2d-large",
    "antmaze": "antmaze", "hopper": "hopper", "halfcheetah": "halfcheetah", "walker2d": "walker2d",
    "frankakitchen": "kitchen",
}


# What the paper's model differs in from the package's presets (and LPTConfig, the module factories): the unit
# action variance of the paper's text and the official code's N(0, 0.02) init of the z pathway, with which
# the generator learned to ignore z on maze2d-umaze (docs/model.md, "Options that decide whether the plan
# is used"), and a return sigma of one unit of the official return scale (the paper leaves sigma a
# hyper-parameter; 1 is the official scale's unit and these presets' value before RETURN_SIGMA). The official
# planner (plan_init="chain") and every size, rate and schedule are the presets' own.
PAPER_MODEL = {"action_std": 1.0, "latent_init": "gpt", "return_sigma": 1.0}


def get_preset(name: str, *, paper: bool = False, **overrides) -> LPTConfig:
    """The preset ``name`` (a copy), with ``overrides`` applied.

    Keyword Args:
        paper: True: the paper's model exactly (:data:`PAPER_MODEL`: ``action_std=1``, ``latent_init="gpt"``),
            for reproduction; False (default): the package's recommended likelihood.

    Raises:
        KeyError: unknown ``name`` (the message lists the presets).
    """
    if name not in PRESETS:
        raise KeyError(f"unknown preset {name!r}; expected one of {sorted(PRESETS)}")
    return apply_overrides(PRESETS[name], {**(PAPER_MODEL if paper else {}), **overrides})


def env_spec_fields(env_spec) -> tuple[str | None, int | None]:
    """``(env id, max_episode_steps)`` of an env spec: a gymnasium ``EnvSpec``, its JSON string
    (how Minari's metadata stores ``env_spec`` / ``eval_env_spec``), a dict, or None."""
    if env_spec is None:
        return None, None
    if isinstance(env_spec, str):
        try:
            env_spec = json.loads(env_spec)
        except ValueError:
            return env_spec, None  # a bare env id
    get = env_spec.get if isinstance(env_spec, dict) else lambda k: getattr(env_spec, k, None)
    steps = get("max_episode_steps")
    return get("id"), (int(steps) if steps else None)


def fit_horizon(cfg: LPTConfig, env_spec) -> LPTConfig:
    """``cfg`` with the evaluation horizon of ``env_spec`` (see :func:`env_spec_fields`), when it has one.

    ``max_episode_steps`` becomes the spec's, and ``max_timestep`` (the timestep-embedding
    table) grows to cover it: Minari's ``antmaze/large`` episodes are 1000 steps where the
    ``antmaze`` preset (the official umaze ``max_len``) says 700.
    """
    _, horizon = env_spec_fields(env_spec)
    if horizon is None:
        return cfg
    return replace(cfg, max_episode_steps=horizon, max_timestep=max(cfg.max_timestep, horizon))


def preset_for(dataset_id: str, *, env_spec=None, paper: bool = False, **overrides) -> LPTConfig:
    """The preset of a dataset id, e.g. ``"torchrl_lpt/maze2d-umaze-v0"``, ``"mujoco/hopper/medium-v0"``,
    ``"D4RL/pointmaze/medium-v2"``, ``"D4RL/kitchen/mixed-v2"``.

    Keyword Args:
        env_spec: the dataset's (evaluation) env spec (``EnvSpec``, Minari's JSON string or a
            dict). When the id names no task, the env id picks the family (``Hopper-v5`` ->
            ``hopper``, ``AntMaze_Large-v4`` -> ``antmaze``); its ``max_episode_steps``
            sets the horizon (:func:`fit_horizon`).
        paper: the paper's model exactly (see :func:`get_preset`).
        **overrides: config fields to change (applied last).

    Raises:
        KeyError: no preset matches (the message lists the presets and names ``"generic"``).
    """
    env_id, _ = env_spec_fields(env_spec)
    key = dataset_id.lower()
    hits = [alias for alias in _ALIASES if alias in key]
    if hits:
        name = _ALIASES[max(hits, key=len)]
    else:
        families = [f for f in _ENV_FAMILIES if env_id and f in env_id.lower()]
        if not families:
            env = f" (env {env_id!r})" if env_id else ""
            raise KeyError(
                f"no preset matches dataset {dataset_id!r}{env}; pass a preset by name (--preset NAME in "
                f"examples/lpt_d4rl.py, get_preset(NAME) in Python), one of {sorted(PRESETS)}. For maze or "
                "locomotion data of your own, 'generic' takes the Gym-locomotion sizes, the data's best return "
                "as target and the env spec's horizon (set return_scale= to about your returns' spread)"
            )
        name = _ENV_FAMILIES[max(families, key=len)]
    return apply_overrides(fit_horizon(get_preset(name, paper=paper), env_spec), overrides)
