"""LPT's configuration schema: :class:`LPTConfig` (every field, with its range checked by
:meth:`LPTConfig.validate`) and the one ``key=value`` parser of the package
(:func:`parse_overrides`, :func:`apply_overrides`; the baselines' configs, the example, the diagnostics and
the studies under experiments/ use it; :func:`apply_planning_overrides` is its form for a trained model).

Every field has a role (:meth:`LPTConfig.role`): *product* (the recommended LPT and its training), *paper*
(the paper's exact setting, one argument away) or *experimental* (kept for study, grouped last). Options
removed from the config (:data:`REMOVED`) are refused with the reason.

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

__all__ = ["LPTConfig", "PLANNING_FIELDS", "REMOVED", "apply_overrides", "apply_planning_overrides", "check_bank_options", "parse_value",
           "parse_overrides"]

from .langevin import OFFICIAL_LANGEVIN_STEP, PLAN_LANGEVIN_STEPS  # noqa: E402  (one definition)


# What each field is for (``"role"`` in a field's metadata; ``--list-overrides`` and docs/model.md's option
# table print it): "product" -- the recommended LPT and its training; "paper" -- kept so that the paper's
# exact setting is one argument away (``get_preset(name, paper=True)``); "experimental" -- kept for study,
# not part of the recommended LPT (docs/results.md says what each measured).
PRODUCT, PAPER, EXPERIMENTAL = "product", "paper", "experimental"

# Options that were removed: what a user who still passes one is told (LPTConfig(**kw), key=value overrides).
REMOVED = {
    "action_token_dropout": "hiding input action tokens in training made the plan carry more but the policy act "
                            "worse (maze2d-umaze: score -6.1 against 16.9 without), and no result kept it",
    "langevin_grad_clip": "no result used a per-chain gradient clip of the learning sampler; LPTLoss("
                          "langevin_grad_clip=...) still takes one",
}


def _field(default, role: str = PRODUCT, note: str = "", experimental_values: tuple = ()):
    """A dataclass field with its role and a one-line ``note`` on it (``--list-overrides`` prints both);
    ``experimental_values``: values of a product field that are kept for study."""
    return dataclasses.field(default=default, metadata={"role": role, "note": note,
                                                        "experimental_values": experimental_values})


def removed_option_error(key: str, where: str) -> str:
    """The message for a removed option ``key`` passed ``where`` (``"LPTConfig(...)"``, ``"override ..."``)."""
    return (f"LPTConfig.{key} was removed in 0.1.x ({where}): {REMOVED[key]}. Drop it from the command or the "
            "call (CHANGELOG.md, 'Removed: research options')")


@dataclass
class LPTConfig:
    """Everything that shapes an LPT run, model + learning + planning.

    Every field is the recommended LPT's (product) unless marked *paper* (the paper's exact setting is one
    argument away: :func:`~torchrl_lpt.presets.get_preset` ``(name, paper=True)``) or *experimental* (kept
    for study, not part of the recommended LPT; grouped last). docs/model.md, "Options", has the table.

    Model (``p_beta``, ``U_alpha``, ``p_gamma``):
        n_layers, n_heads, hidden: Transformer size ("embedding dimension").
        context_length: ``K`` in steps.
        latent_tokens, latent_dim: ``z`` is ``[latent_tokens, latent_dim]``;
            ``latent_dim=None`` takes ``hidden`` (official: 4 tokens of the embedding size).
        prior: ``"unet"`` | ``"mlp"`` | ``"identity"`` (the paper's "w/o UNet" ablation).
        unet_dim, unet_dim_mults: UNet-1D size (appendix: 16, (1, 2, 4, 8)).
        return_hidden, return_sigma: return head width and ``sigma`` (normalised units).
        return_scale: the return head models ``(y - return_loc) / return_scale``; None (default): the
            dataset's (the official LPT scale of its env family, 1000 for Gym-MuJoCo; data of no known family:
            the returns' mean and standard deviation); a number: that scale. *Experimental* value ``"std"``:
            the training returns' standard deviation at the dataset's ``return_loc`` (on maze2d-medium it made
            the return head fit, error 5.3 -> 1.2, but did not raise the score, and made LPT-EI's planning
            chain overshoot at the official step).
        dropout: Transformer dropout.
        max_timestep: timestep-embedding table size (official ``max_len``, the longest episode).
        action_bound: continuous actions are tanh-squashed into ``[-b, b]``; None: unbounded.
        action_std: ``sigma_a`` of the Gaussian action likelihood. Default 0.5 (paper: 1; official
            code: 0.71): near the residual action noise of the data, the maximum-likelihood choice.
        attention: the generator's windowed self-attention kernel: ``"auto"`` (flex_attention on CUDA,
            the blocked kernel on the CPU), ``"blocked"`` or ``"flex"`` (docs/scaling.md). Same values.
        latent_init (*paper*): ``"default"`` (PyTorch's init, the default here) or ``"gpt"`` (N(0, 0.02), as
            every other layer; the paper's code) for the ``z`` pathway of the generator (see
            :class:`~torchrl_lpt.modules.TrajectoryGenerator`). With ``"gpt"`` and ``action_std=1`` the
            generator learned to ignore ``z`` on maze2d-umaze (plan information gain +0.0003 nats/step
            against +0.23 with these defaults; docs/model.md, "Options that decide whether the plan is used").

    Learning (Algorithm 1):
        lr, weight_decay: AdamW. batch_size: trajectories per batch.
        train_steps: gradient steps. warmup_ratio: fraction of ``train_steps`` of linear warm-up.
        lr_decay: ``"linear"`` (to 0 at ``train_steps``, as the official HF Trainer) or ``"constant"``.
        grad_clip: max global gradient norm (official ``max_grad_norm=0.25``).
        return_weight: weight of ``loss_return`` (official ``reward_weight=0.25``).
        sampler: ``"length"`` (official ``sample_by_length``) or ``"uniform"``.
        langevin_steps, langevin_steps_persistent: ``N`` from noise / from a persistent chain.
        langevin_step_size: ``s`` (see the module docstring).
        langevin_chunk, activation_checkpoint: memory for compute, the same maths (docs/performance.md,
            "Memory"): the sampler takes ``langevin_chunk`` trajectories at a time (None: the batch), and the
            generator recomputes its blocks in the MLE backward instead of keeping their activations.
        bucket_by_length: compute for nothing, the same maths: the loss runs a batch's trajectories in groups of
            similar length, each cut to its longest (``LPTLoss(bucket_by_length=)``; docs/performance.md,
            "Trajectories of unequal length"). Default True.

    Planning (Algorithm 2):
        plan_langevin_steps, plan_step_size: the planning sampler (official: 20 steps). A return head that
            is sharp in ``z`` can make the official step overshoot at ``w > 1``; a tenth of the step with ten
            times the steps is stable (docs/model.md).
        plan_init: ``"chain"`` (default: start from the best training trajectory's chain, as the official
            code) or ``"noise"`` (as the paper's text). *Experimental* value ``"posteriors"``: start from a
            posterior of a training trajectory whose return is near the target (the fields of the
            experimental section below; docs/results.md, "maze2d-umaze with plans drawn near the start").
        guidance_weight: ``w`` of plain LPT (1). guidance_weight_ei: ``w`` of LPT-EI.
        max_episode_steps: evaluation horizon; None: the env's own.
        env_target (*paper*): the official ``env_targets`` (data units), used with ``--target-return
            env_target``; the default planning target is the dataset's best return (targets far above the
            data throw the plan off the posteriors' manifold, docs/model.md).

    Experimental (kept for study; ``plan_init="posteriors"`` only; not the paper's planner):
        plan_bank: the posteriors drawn from: ``"fresh"`` (inferred with the final model, 30 Langevin steps
            from noise, for the trajectories near the planning target) or ``"chains"`` (the stored training
            chains; free, but they moved the behaviour less on maze2d-umaze, docs/model.md).
        plan_bank_k: how many training trajectories (nearest the target's return) the draw is among.
        plan_bank_start_k: 0 (default): that draw knows the target return only. ``N >= 1``: among the
            ``plan_bank_k``, it is among the ``N`` whose first observation is nearest the episode's
            (``p(z0 | y, s_0)``, beyond the paper; docs/results.md, "maze2d-umaze with plans drawn near the
            start").

    Removed options (:data:`REMOVED`) are refused with the reason they were removed.
    """

    # model
    n_layers: int = _field(3)
    n_heads: int = _field(1)
    hidden: int = _field(128)
    context_length: int = _field(32)
    latent_tokens: int = _field(4)
    latent_dim: int | None = _field(None)
    prior: str = _field("unet")
    unet_dim: int = _field(16)
    unet_dim_mults: tuple = _field((1, 2, 4, 8))
    return_hidden: int = _field(128)
    return_sigma: float = _field(1.0)
    return_scale: float | str | None = _field(None, note="'std': the training returns' standard deviation",
                                              experimental_values=("std",))
    dropout: float = _field(0.1)
    max_timestep: int = _field(1000)
    action_bound: float | None = _field(1.0)
    # Not the paper's unit variance (nor, below, its N(0, 0.02) init): with those the generator ignored z on
    # maze2d-umaze (docs/model.md, "Options that decide whether the plan is used"); these two make it use z.
    action_std: float = _field(0.5)
    attention: str = _field("auto")
    latent_init: str = _field("default", PAPER, "the paper's code: 'gpt' (get_preset(NAME, paper=True))")
    # learning
    lr: float = _field(1e-4)
    weight_decay: float = _field(1e-4)
    batch_size: int = _field(500)
    train_steps: int = _field(20_000)
    warmup_ratio: float = _field(0.1)
    lr_decay: str = _field("linear")
    grad_clip: float = _field(0.25)
    return_weight: float = _field(0.25)
    sampler: str = _field("length")
    langevin_steps: int = _field(15)
    langevin_steps_persistent: int = _field(2)
    langevin_step_size: float = _field(OFFICIAL_LANGEVIN_STEP)
    langevin_chunk: int | None = _field(None)
    activation_checkpoint: bool = _field(False)
    bucket_by_length: bool = _field(True)
    # planning
    plan_langevin_steps: int = _field(PLAN_LANGEVIN_STEPS)
    plan_step_size: float = _field(OFFICIAL_LANGEVIN_STEP)
    plan_init: str = _field("chain", note="'posteriors': plans drawn from the posteriors near the target",
                            experimental_values=("posteriors",))
    guidance_weight: float = _field(1.0)
    guidance_weight_ei: float = _field(3.0)
    max_episode_steps: int | None = _field(None)
    env_target: float | None = _field(None, PAPER, "the official target y, planned for with --target-return env_target")
    # ---- experimental: kept for study, not the recommended LPT (plan_init="posteriors" only) ----
    plan_bank: str = _field("fresh", EXPERIMENTAL, "with plan_init='posteriors'")
    plan_bank_k: int = _field(16, EXPERIMENTAL, "with plan_init='posteriors'")
    plan_bank_start_k: int = _field(0, EXPERIMENTAL, "with plan_init='posteriors'; beyond the paper")
    # bookkeeping
    name: str = _field("custom")

    def __new__(cls, *args, **kwargs):
        removed = sorted(set(kwargs) & set(REMOVED))
        if removed:
            raise TypeError(removed_option_error(removed[0], f"LPTConfig({removed[0]}=...)"))
        return super().__new__(cls)

    @staticmethod
    def role(name: str) -> str:
        """``"product"``, ``"paper"`` or ``"experimental"``: what the field ``name`` is for."""
        return _FIELDS[name].metadata["role"]

    @staticmethod
    def note(name: str) -> str:
        """A one-line note on the field ``name`` where it is not plainly the recommended LPT's ('' otherwise)."""
        return _FIELDS[name].metadata["note"]

    @staticmethod
    def experimental_values(name: str) -> tuple:
        """The values of the field ``name`` that are kept for study (e.g. ``plan_init="posteriors"``)."""
        return _FIELDS[name].metadata["experimental_values"]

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
            ("langevin_chunk", self.langevin_chunk is None or (isinstance(self.langevin_chunk, int)
                                                              and not isinstance(self.langevin_chunk, bool)
                                                              and self.langevin_chunk >= 1),
             "None or an int >= 1 (trajectories per chunk)"),
            ("activation_checkpoint", isinstance(self.activation_checkpoint, bool), "True or False"),
            ("bucket_by_length", isinstance(self.bucket_by_length, bool), "True or False"),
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
        """The config of ``d`` (a checkpoint's ``config``): fields it lacks take their defaults, fields it has that
        no longer exist (an older version's, :data:`REMOVED` ones included) are dropped."""
        known = {f.name for f in fields(cls)}
        d = {k: (tuple(v) if k == "unet_dim_mults" else v) for k, v in d.items() if k in known}
        return cls(**d)


_FIELDS = {f.name: f for f in fields(LPTConfig)}

# The fields that change how a trained model plans and is evaluated, not the model nor its training: what the
# diagnostics and the studies, which start from a checkpoint, take as ``key=value`` overrides.
PLANNING_FIELDS = ("plan_langevin_steps", "plan_step_size", "plan_init", "guidance_weight", "guidance_weight_ei",
                   "max_episode_steps", "env_target", "plan_bank", "plan_bank_k", "plan_bank_start_k")


def _check_keys(name: str, keys, known, item=lambda key: key) -> None:
    for key in keys:
        if name == "LPTConfig" and key in REMOVED:
            raise KeyError(removed_option_error(key, f"override {item(key)!r}"))
        if key not in known:
            raise KeyError(f"unknown {name} field {key!r} in override {item(key)!r}; known fields: {sorted(known)}")


def _replace_checked(cfg: LPTConfig, overrides: dict) -> LPTConfig:
    _check_keys("LPTConfig", overrides, _FIELDS, lambda key: f"{key}={overrides[key]!r}")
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
    each value parsed into its field's type. The one parser of the package: LPT's config and the baselines',
    the example, the diagnostics and the studies under experiments/.

    Raises:
        KeyError: an unknown field (the message lists the known ones) or a removed one (:data:`REMOVED`: the
            message says why). ValueError: an item without ``=`` or a value that does not parse.
    """
    name = cls.__name__
    hints = typing.get_type_hints(cls)
    known = {f.name for f in fields(cls)}
    parsed = {}
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"{name} override {item!r} is not of the form key=value")
        key, text = (part.strip() for part in item.split("=", 1))
        _check_keys(name, [key], known, lambda _: item)
        try:
            parsed[key] = parse_value(text, hints[key])
        except ValueError as err:
            raise ValueError(f"override {item!r}: {err}") from None
    return parsed


def apply_overrides(cfg: LPTConfig, overrides, *, only=None) -> LPTConfig:
    """Apply ``["key=value", ...]`` (or a dict of fields) to a config; returns a new config.

    Keyword Args:
        only: the fields that may be overridden (e.g. :data:`PLANNING_FIELDS` for a trained model's config);
            None: every field.

    Raises:
        KeyError: an unknown or removed key, or one outside ``only``. ValueError: a value that does not parse or
            is out of range.
    """
    parsed = dict(overrides) if isinstance(overrides, dict) else parse_overrides(LPTConfig, overrides)
    if only is not None:
        fixed = [k for k in parsed if k not in only]
        if fixed:
            raise KeyError(f"{fixed[0]!r} is set by the trained model (its checkpoint's config), not by an override "
                           f"here; these keys can be overridden: {', '.join(only)}")
    return _replace_checked(cfg, parsed)


def check_bank_options(plan_init: str, *, bank=None, k: int | None = None, start_k: int | None = None) -> None:
    """The plan-bank rule, written once: a bank, its ``plan_bank_k`` and ``plan_bank_start_k`` pick the posteriors a
    plan starts from, so they come with ``plan_init="posteriors"`` only (``None`` / 0: not given). ``ValueError``
    naming what was given. :class:`~torchrl_lpt.planning.PlanStart` and :func:`apply_planning_overrides` apply it."""
    given = [name for name, value in (("plan_bank", bank), ("plan_bank_k", k), ("plan_bank_start_k", start_k or None))
             if value is not None]
    if given and plan_init != "posteriors":
        one = len(given) == 1
        raise ValueError(f"{' and '.join(given)} {'chooses' if one else 'choose'} among posteriors: "
                         f"{'it needs' if one else 'they need'} plan_init=posteriors, got plan_init={plan_init!r}")


def apply_planning_overrides(cfg: LPTConfig, overrides) -> LPTConfig:
    """``key=value`` overrides of how a trained model plans (:data:`PLANNING_FIELDS` only) on its checkpoint's
    config: what ``python -m torchrl_lpt.diagnostics`` and the studies that start from a checkpoint take.

    Raises:
        KeyError: a key outside :data:`PLANNING_FIELDS`. ValueError: a bad value, or a ``plan_bank*`` key
            while the plans do not start from the posteriors (``plan_init`` other than ``"posteriors"``).
    """
    parsed = dict(overrides) if isinstance(overrides, dict) else parse_overrides(LPTConfig, overrides)
    cfg = apply_overrides(cfg, parsed, only=PLANNING_FIELDS)
    check_bank_options(cfg.plan_init, bank=parsed.get("plan_bank"), k=parsed.get("plan_bank_k"),
                       start_k=parsed.get("plan_bank_start_k"))
    return cfg
