"""LPT's configuration schema: :class:`LPTConfig` (every field, with its range checked by
:meth:`LPTConfig.validate`) and the one ``key=value`` parser of the package
(:func:`parse_overrides`, :func:`apply_overrides`; the baselines' configs use it too).

The per-task values (the paper's appendix tables and the official code's settings) are data in
:mod:`torchrl_lpt.presets` (``PRESETS``, :func:`~torchrl_lpt.presets.get_preset`,
:func:`~torchrl_lpt.presets.preset_for`, :func:`~torchrl_lpt.presets.fit_horizon`).

Two conventions to know:

* ``context_length`` is ``K`` in *steps* (the tables' "context length").
* ``langevin_step_size`` is ``s`` of the paper's eq. (Langevin),
  ``z <- z + s grad log pi + sqrt(2 s) eps``. The tables' "0.3" is the official
  code's step in another parametrisation (``z <- z + s^2/2 grad log pi + s eps``),
  i.e. ``s = 0.3^2 / 2 = 0.045`` here; that is the default.
"""
from __future__ import annotations

import dataclasses
import re
import typing
from dataclasses import dataclass, fields, replace

__all__ = ["LPTConfig", "apply_overrides", "parse_value", "parse_overrides"]

from .langevin import OFFICIAL_LANGEVIN_STEP, PLAN_LANGEVIN_STEPS  # noqa: E402  (one definition)


@dataclass
class LPTConfig:
    """Everything that shapes an LPT run, model + learning + planning.

    Model (``p_beta``, ``U_alpha``, ``p_gamma``):
        n_layers, n_heads, hidden: Transformer size ("embedding dimension").
        context_length: ``K`` in steps.
        latent_tokens, latent_dim: ``z`` is ``[latent_tokens, latent_dim]``;
            ``latent_dim=None`` takes ``hidden`` (official: 4 tokens of the embedding size).
        prior: ``"unet"`` | ``"mlp"`` | ``"identity"`` (the paper's "w/o UNet").
        unet_dim, unet_dim_mults: UNet-1D size (appendix: 16, (1, 2, 4, 8)).
        return_hidden, return_sigma: return head width and ``sigma`` (normalised units).
        dropout: Transformer dropout.
        max_timestep: timestep-embedding table size (official ``max_len``, the longest episode).
        action_bound: continuous actions are tanh-squashed into ``[-b, b]``; None: unbounded.
        action_std: ``sigma_a`` of the Gaussian action likelihood. Default 0.5 (paper: 1; official
            code: 0.71): near the residual action noise of the data, the maximum-likelihood choice.
        latent_init: ``"default"`` (PyTorch's init, the default here) or ``"gpt"`` (N(0, 0.02), as every
            other layer; the paper's code) for the ``z`` pathway of the generator (see
            :class:`~torchrl_lpt.modules.TrajectoryGenerator`). With ``"gpt"`` and ``action_std=1`` the
            generator learned to ignore ``z`` on maze2d-umaze (plan information gain +0.0003
            nats/step against +0.23 with these defaults; docs/model.md, "Options that decide whether the plan is used").
        action_token_dropout: probability of hiding an input action token in training (0: paper).
        attention: the generator's windowed self-attention kernel: ``"auto"`` (flex_attention on CUDA,
            the blocked kernel on the CPU), ``"blocked"`` or ``"flex"`` (docs/scaling.md).

    Learning (Algorithm 1):
        lr, weight_decay: AdamW. batch_size: trajectories per batch.
        train_steps: gradient steps. warmup_ratio: fraction of ``train_steps`` of linear warm-up.
        lr_decay: ``"linear"`` (to 0 at ``train_steps``, as the official HF Trainer) or ``"constant"``.
        grad_clip: max global gradient norm (official ``max_grad_norm=0.25``).
        return_weight: weight of ``loss_return`` (official ``reward_weight=0.25``).
        sampler: ``"length"`` (official ``sample_by_length``) or ``"uniform"``.
        langevin_steps, langevin_steps_persistent: ``N`` from noise / from a persistent chain.
        langevin_step_size: ``s`` (see the module docstring). langevin_grad_clip: per-chain clip.

    Planning (Algorithm 2):
        env_target: the official ``env_targets`` (data units), used with ``--target-return env_target``;
            the default planning target is the dataset's best return (targets far above the data
            throw the plan off the posteriors' manifold, docs/model.md).
        return_scale: the return head models ``(y - return_loc) / return_scale``; None: the dataset's
            (the official LPT scale of its env family, 1000 for Gym-MuJoCo); ``"std"``: the standard
            deviation of the training returns, so that ``return_sigma`` is in units of the data's own
            spread. The official scales were chosen for D4RL's returns; on data whose returns spread
            much less (our generated hopper medium-replay: std 169) ``return_sigma=1`` at scale 1000 is
            6 standard deviations and the return head ignores ``z`` (docs/results.md, "Hopper medium-replay").
        plan_langevin_steps, plan_step_size: the planning sampler (official: 20 steps). A return head that
            is sharp in ``z`` (``return_scale="std"`` with a small ``return_sigma``) can make the official step
            overshoot at ``w > 1``; a tenth of the step with ten times the steps is stable (docs/model.md).
        plan_init: ``"chain"`` (start from the best training trajectory's chain, as the
            official code), ``"noise"`` (as the paper's text) or ``"posteriors"`` (start from a
            posterior of a training trajectory whose return is near the target, one drawn per plan
            among the ``plan_bank_k`` nearest: plans on the posteriors' manifold, docs/model.md).
        plan_bank: the posteriors of ``plan_init="posteriors"``: ``"fresh"`` (inferred with the final
            model, 30 Langevin steps from noise, for the trajectories near the planning target) or
            ``"chains"`` (the stored training chains; free, but they moved the behaviour less on
            maze2d-umaze, docs/model.md).
        plan_bank_k: how many training trajectories ``plan_init="posteriors"`` draws from.
        plan_bank_start_k: 0 (default): that draw knows the target return only. ``N >= 1``: among the
            ``plan_bank_k``, it is among the ``N`` whose first observation is nearest the episode's
            (``p(z0 | y, s_0)``, beyond the paper; docs/model.md).
        guidance_weight: ``w`` of plain LPT (1). guidance_weight_ei: ``w`` of LPT-EI.
        max_episode_steps: evaluation horizon; None: the env's own.
    """

    # model
    n_layers: int = 3
    n_heads: int = 1
    hidden: int = 128
    context_length: int = 32
    latent_tokens: int = 4
    latent_dim: int | None = None
    prior: str = "unet"
    unet_dim: int = 16
    unet_dim_mults: tuple = (1, 2, 4, 8)
    return_hidden: int = 128
    return_sigma: float = 1.0
    dropout: float = 0.1
    max_timestep: int = 1000
    action_bound: float | None = 1.0
    # Not the paper's unit variance and N(0, 0.02) init: with those the generator ignored z on
    # maze2d-umaze (docs/model.md, "Options that decide whether the plan is used"); these two make it use z.
    action_std: float = 0.5
    latent_init: str = "default"
    action_token_dropout: float = 0.0
    attention: str = "auto"
    # learning
    lr: float = 1e-4
    weight_decay: float = 1e-4
    batch_size: int = 500
    train_steps: int = 20_000
    warmup_ratio: float = 0.1
    lr_decay: str = "linear"
    grad_clip: float = 0.25
    return_weight: float = 0.25
    sampler: str = "length"
    langevin_steps: int = 15
    langevin_steps_persistent: int = 2
    langevin_step_size: float = OFFICIAL_LANGEVIN_STEP
    langevin_grad_clip: float | None = None
    # planning
    env_target: float | None = None
    return_scale: float | str | None = None
    plan_langevin_steps: int = PLAN_LANGEVIN_STEPS
    plan_step_size: float = OFFICIAL_LANGEVIN_STEP
    plan_init: str = "chain"
    plan_bank: str = "fresh"
    plan_bank_k: int = 16
    plan_bank_start_k: int = 0
    guidance_weight: float = 1.0
    guidance_weight_ei: float = 3.0
    max_episode_steps: int | None = None
    # bookkeeping
    name: str = "custom"

    def __post_init__(self):
        self.validate()

    @property
    def guidance_acts(self) -> bool:
        """Whether LPT-EI plans otherwise than LPT: the guidance weight ``w`` enters through the planning
        Langevin steps only, so with ``plan_langevin_steps=0`` (the start is the plan) or equal weights the two
        are one planner, and only LPT is reported."""
        return self.plan_langevin_steps > 0 and self.guidance_weight_ei != self.guidance_weight

    @property
    def planner(self) -> str:
        """The planner in words, for tables: where each plan starts and how it is refined."""
        if self.plan_init == "posteriors":
            start = (f"a posterior of one of the {self.plan_bank_k} training trajectories whose returns are nearest y"
                     + (f", among the {self.plan_bank_start_k} of them that started nearest the episode"
                        if self.plan_bank_start_k else "") + f" ({self.plan_bank} bank)")
        else:
            start = {"chain": "the best training trajectory's chain (the official code)",
                     "noise": "noise (the paper's text)"}[self.plan_init]
        refine = (f"then {self.plan_langevin_steps} Langevin steps of size {self.plan_step_size:g} on "
                  f"p(z0) p(y | z)^w (w = {self.guidance_weight:g} LPT, {self.guidance_weight_ei:g} LPT-EI)"
                  if self.plan_langevin_steps else "no Langevin steps: the start is the plan (LPT-EI would be LPT)")
        return f"plans start from {start}; {refine}"

    @property
    def latent_shape(self) -> tuple[int, int]:
        return (self.latent_tokens, self.hidden if self.latent_dim is None else self.latent_dim)

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first field out of its range."""
        checks = [
            ("n_layers", self.n_layers >= 1, ">= 1"),
            ("n_heads", self.n_heads >= 1 and self.hidden % self.n_heads == 0, f">= 1 and divide hidden={self.hidden}"),
            ("context_length", self.context_length >= 1, ">= 1 step"),
            ("latent_tokens", self.latent_tokens >= 1, ">= 1"),
            ("prior", self.prior in ("unet", "mlp", "identity"), "'unet', 'mlp' or 'identity'"),
            ("action_std", self.action_std > 0, "> 0"),
            ("return_sigma", self.return_sigma > 0, "> 0 (the return likelihood's standard deviation)"),
            ("return_weight", self.return_weight >= 0, ">= 0"),
            ("dropout", 0 <= self.dropout < 1, "in [0, 1)"),
            ("latent_init", self.latent_init in ("gpt", "default"), "'gpt' or 'default'"),
            ("action_token_dropout", 0 <= self.action_token_dropout < 1, "in [0, 1)"),
            ("attention", self.attention in ("auto", "blocked", "flex"), "'auto', 'blocked' or 'flex'"),
            ("lr", self.lr > 0, "> 0"),
            ("weight_decay", self.weight_decay >= 0, ">= 0"),
            ("batch_size", self.batch_size >= 1, ">= 1"),
            ("train_steps", self.train_steps >= 0, ">= 0"),
            ("warmup_ratio", 0 <= self.warmup_ratio < 1, "in [0, 1)"),
            ("lr_decay", self.lr_decay in ("linear", "constant"), "'linear' or 'constant'"),
            ("grad_clip", self.grad_clip is None or self.grad_clip > 0, "> 0 or None"),
            ("sampler", self.sampler in ("length", "uniform"), "'length' or 'uniform'"),
            ("langevin_steps", self.langevin_steps >= 1, ">= 1"),
            ("langevin_steps_persistent", self.langevin_steps_persistent >= 0, ">= 0"),
            ("langevin_step_size", self.langevin_step_size > 0, "> 0"),
            # 0: the start is the plan (the best training chain with plan_init='chain', a prior draw with 'noise')
            ("plan_langevin_steps", self.plan_langevin_steps >= 0, ">= 0"),
            ("plan_step_size", self.plan_step_size > 0, "> 0"),
            ("plan_init", self.plan_init in ("chain", "noise", "posteriors"), "'chain', 'noise' or 'posteriors'"),
            ("plan_bank", self.plan_bank in ("fresh", "chains"), "'fresh' or 'chains'"),
            ("plan_bank_k", isinstance(self.plan_bank_k, int) and self.plan_bank_k >= 1, "an int >= 1"),
            ("plan_bank_start_k", isinstance(self.plan_bank_start_k, int) and not isinstance(self.plan_bank_start_k, bool)
             and self.plan_bank_start_k >= 0, "an int >= 0 (0: the draw knows the return only)"),
            ("guidance_weight", 0 <= self.guidance_weight < float("inf"), "a finite number >= 0"),
            ("guidance_weight_ei", 0 <= self.guidance_weight_ei < float("inf"), "a finite number >= 0"),
            ("env_target", self.env_target is None or self.env_target == self.env_target, "a finite number or None"),
            ("return_scale", self.return_scale is None or self.return_scale == "std"
             or (not isinstance(self.return_scale, str) and self.return_scale > 0), "> 0, 'std' or None"),
        ]
        for name, ok, expected in checks:
            if not ok:
                raise ValueError(f"LPTConfig.{name}={getattr(self, name)!r} is invalid: expected {expected}")
        if self.env_target is not None and abs(self.env_target) == float("inf"):
            raise ValueError(f"LPTConfig.env_target={self.env_target!r} is invalid: expected a finite number or None")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "LPTConfig":
        known = {f.name for f in fields(cls)}
        d = {k: (tuple(v) if k == "unet_dim_mults" else v) for k, v in d.items() if k in known}
        return cls(**d)


def _replace_checked(cfg: LPTConfig, overrides: dict) -> LPTConfig:
    known = {f.name for f in fields(LPTConfig)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise KeyError(f"unknown LPTConfig field(s) {unknown}; known fields: {sorted(known)}")
    return replace(cfg, **overrides)


def parse_value(text: str, hint):
    """Parse a command-line string into a field's type (``typing.get_type_hints`` of its dataclass;
    ``"none"`` -> None for an optional field)."""
    args = typing.get_args(hint)
    optional = type(None) in args
    base = next((a for a in args if a is not type(None)), hint) if args else hint
    if text.lower() in ("none", "null") and (optional or base is type(None)):
        return None
    if base is bool:
        if text.lower() in ("1", "true", "yes", "on"):
            return True
        if text.lower() in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"expected a boolean, got {text!r}")
    if base is tuple or typing.get_origin(base) is tuple:
        return tuple(int(v) for v in re.split(r"[,\s]+", text.strip("()[] ")) if v)
    if base is int:
        return int(float(text)) if re.fullmatch(r"[+-]?\d+(\.0*)?(e\+?\d+)?", text.lower()) else int(text)
    if base is float:
        try:
            return float(text)
        except ValueError:
            if str in args:  # e.g. ``float | str | None``: a number, else the word itself
                return text
            raise
    return text


def parse_overrides(cls, overrides) -> dict:
    """``["key=value", ...]`` (TorchRL sota-script style) -> ``{field: value}`` for the dataclass ``cls``,
    each value parsed into its field's type. The one parser of the package: LPT's config and the baselines'.

    Raises:
        KeyError: an unknown field (the message lists the known ones). ValueError: an item without ``=``
            or a value that does not parse.
    """
    name = cls.__name__
    hints = typing.get_type_hints(cls)
    known = {f.name for f in fields(cls)}
    parsed = {}
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"{name} override {item!r} is not of the form key=value")
        key, text = (part.strip() for part in item.split("=", 1))
        if key not in known:
            raise KeyError(f"unknown {name} field {key!r} in override {item!r}; known fields: {sorted(known)}")
        try:
            parsed[key] = parse_value(text, hints[key])
        except ValueError as err:
            raise ValueError(f"override {item!r}: {err}") from None
    return parsed


def apply_overrides(cfg: LPTConfig, overrides) -> LPTConfig:
    """Apply ``["key=value", ...]`` (or a dict of fields) to a config; returns a new config.

    Raises:
        KeyError: an unknown key. ValueError: a value that does not parse or is out of range.
    """
    if isinstance(overrides, dict):
        return _replace_checked(cfg, overrides)
    return _replace_checked(cfg, parse_overrides(LPTConfig, overrides))
