"""Builds LPT's parts from a dataset's spec and an :class:`~torchrl_lpt.config.LPTConfig`: one factory for
the library (:func:`~torchrl_lpt.train.train`, :func:`~torchrl_lpt.checkpoint.load_checkpoint`), the
examples and the benchmarks.

* :func:`dataset_spec` -- what a model needs from its training data (sizes, normalisation, source).
* :func:`make_lpt_modules` -- prior ``U_alpha``, trajectory generator ``p_beta`` and return head
  ``p_gamma``; :func:`build_loss` -- the three inside an :class:`~torchrl_lpt.LPTLoss` (the loss owns
  them, so ``loss.state_dict()`` is the model).
* :func:`make_optimizer` / :func:`make_scheduler` -- AdamW and the linear warm-up / decay schedule.
* :func:`make_actor` -- the :class:`~torchrl_lpt.actor.LPTActor` sharing the loss's modules, with the config's
  planning sampler and a :class:`~torchrl_lpt.planning.PlanStart` (the target and the plan's start:
  :mod:`torchrl_lpt.planning`).
"""
from __future__ import annotations

import warnings

import torch
from torch import nn

from .actor import LPTActor
from .config import LPTConfig
from .modules import make_prior, make_return_head, make_trajectory_generator
from .objectives import LPTLoss
from .planning import PlanStart

__all__ = [
    "MODEL_FIELDS",
    "dataset_spec",
    "make_lpt_modules",
    "return_scale",
    "build_loss",
    "make_optimizer",
    "make_scheduler",
    "training_split",
    "make_actor",
]

# LPTConfig fields that shape the parameters: a resumed run must keep them.
MODEL_FIELDS = ("n_layers", "n_heads", "hidden", "context_length", "latent_tokens", "latent_dim", "prior",
                "unet_dim", "unet_dim_mults", "return_hidden", "max_timestep")


def dataset_spec(dataset) -> dict:
    """What a model trained on ``dataset`` needs from it: sizes, normalisation, source."""
    return {
        "obs_dim": int(dataset.obs_dim),
        "action_dim": int(dataset.action_dim),
        "discrete": bool(dataset.discrete),
        "n_traj": len(dataset),
        "max_length": int(dataset.max_length),
        "source": str(dataset.metadata.get("source", "?")),
        "return_loc": float(dataset.return_loc),
        "return_scale": float(dataset.return_scale),
        "return_max": float(dataset.returns.max()),
        "return_std": float(dataset.returns.float().std(unbiased=False)),
        "obs_loc": dataset.obs_loc.clone(),
        "obs_scale": dataset.obs_scale.clone(),
    }


def make_lpt_modules(spec: dict, cfg: LPTConfig, **generator_kwargs):
    """Prior ``U_alpha`` (``z0 -> z``), trajectory generator ``p_beta`` (``observation, action, z ->
    action_pred``) and return head ``p_gamma`` (``z -> return_pred``) for ``spec``, as ``TensorDictModule`` s.

    Args:
        spec: :func:`dataset_spec` of the training data (or a checkpoint's ``spec``); ``obs_dim``,
            ``action_dim``, ``discrete``, ``obs_loc`` / ``obs_scale``, ``return_loc`` / ``return_scale``.
        cfg: the run's config.

    Keyword Args:
        **generator_kwargs: more :class:`~torchrl_lpt.modules.TrajectoryGenerator` arguments that no config
            field sets (the benchmarks' ``attention_window``).

    Returns:
        ``(prior, trajectory_generator, return_head)``.
    """
    latent = cfg.latent_shape
    prior_kw = dict(dim=cfg.unet_dim, dim_mults=tuple(cfg.unet_dim_mults)) if cfg.prior == "unet" else {}
    prior = make_prior(latent, cfg.prior, **prior_kw)
    bound = None if (spec["discrete"] or cfg.action_bound is None) else float(cfg.action_bound)
    gen = make_trajectory_generator(
        spec["obs_dim"], spec["action_dim"], latent_shape=latent, context_length=cfg.context_length,
        hidden=cfg.hidden, n_layers=cfg.n_layers, n_heads=cfg.n_heads, discrete=spec["discrete"],
        action_low=None if bound is None else -bound, action_high=bound, max_timestep=cfg.max_timestep,
        obs_loc=spec["obs_loc"], obs_scale=spec["obs_scale"], dropout=cfg.dropout, action_std=cfg.action_std,
        latent_init=cfg.latent_init, attention=cfg.attention, activation_checkpoint=cfg.activation_checkpoint,
        **generator_kwargs,
    )
    scale = return_scale(spec, cfg)
    warn_far_return_scale(scale, spec, sigma=cfg.return_sigma)
    head = make_return_head(latent, hidden=cfg.return_hidden, sigma=cfg.return_sigma,
                            return_loc=spec["return_loc"], return_scale=scale)
    return prior, gen, head


# A return likelihood this many times wider or narrower than the returns' spread is a slip, not a choice:
# the return term then either drowns the trajectory term or says nothing about z.
FAR_RETURN_SCALE = 10.0


def warn_far_return_scale(scale: float, spec: dict, *, sigma: float) -> None:
    """Warn when the return head's standard deviation in return units, ``sigma * scale`` (``return_sigma``
    times ``return_scale``), is over :data:`FAR_RETURN_SCALE` times the training returns' standard deviation
    (``spec["return_std"]``, data units), or under a :data:`FAR_RETURN_SCALE`-th of it. A preset's official
    scale with its ``return_sigma=0.1`` (10 return units of maze2d's 100) is then quiet on returns that spread
    by 9, and the paper's ``return_sigma=1`` on the same data is not."""
    std = spec.get("return_std")
    if not std or not scale or not sigma:
        return
    width = sigma * scale
    ratio = width / std
    if ratio > FAR_RETURN_SCALE or ratio < 1 / FAR_RETURN_SCALE:
        warnings.warn(
            f"return_sigma x return_scale = {sigma:.3g} x {scale:.4g} = {width:.4g} is {ratio:.3g}x the training "
            f"returns' standard deviation {std:.4g} (data {spec.get('source', '?')!r}): the return head's spread is "
            f"then far from the returns'. Set return_scale (or return_sigma) so that their product is near "
            f"{std:.3g} (return_scale='std' with return_sigma=1 is that) unless this is the paper's setting you "
            "mean to reproduce", UserWarning, stacklevel=3)


def return_scale(spec: dict, cfg: LPTConfig) -> float:
    """The return head's ``return_scale`` for ``cfg.return_scale``: a number as given, None the dataset's,
    ``"std"`` the training returns' standard deviation (``spec["return_std"]``)."""
    if cfg.return_scale is None:
        return float(spec["return_scale"])
    if cfg.return_scale == "std":
        if "return_std" not in spec:
            raise ValueError("return_scale='std' needs the training returns' std, which this spec (an older "
                             "checkpoint's?) lacks; pass a number as return_scale")
        return float(spec["return_std"])
    return float(cfg.return_scale)


def build_loss(spec: dict, cfg: LPTConfig, **loss_kwargs) -> LPTLoss:
    """:func:`make_lpt_modules` inside an ``LPTLoss`` with the config's Langevin settings (the loss owns the
    three modules, so ``loss.state_dict()`` is the model).

    Args:
        spec: :func:`dataset_spec` of the training data (or a checkpoint's ``spec``).
        cfg: the run's config.

    Keyword Args:
        **loss_kwargs: more ``LPTLoss`` arguments that no config field sets (e.g. ``reduction="none"``).
    """
    return LPTLoss(*make_lpt_modules(spec, cfg), langevin_steps=cfg.langevin_steps,
                   langevin_steps_persistent=cfg.langevin_steps_persistent,
                   langevin_step_size=cfg.langevin_step_size,
                   return_weight=cfg.return_weight, langevin_chunk=cfg.langevin_chunk,
                   bucket_by_length=cfg.bucket_by_length, **loss_kwargs)


def make_optimizer(loss: nn.Module, cfg: LPTConfig) -> torch.optim.Optimizer:
    """AdamW over the three modules (official: ``adamw_torch``, weight decay 1e-4)."""
    return torch.optim.AdamW(loss.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)


def make_scheduler(optimizer, cfg: LPTConfig, total_steps: int | None = None):
    """Linear warm-up over ``warmup_ratio * total_steps``, then linear decay to 0 (or constant)."""
    total = max(int(total_steps if total_steps is not None else cfg.train_steps), 1)
    warmup = int(cfg.warmup_ratio * total)

    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        if cfg.lr_decay == "constant":
            return 1.0
        return max(0.0, (total - step) / max(total - warmup, 1))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def training_split(dataset, n_train: int, name: str = "the dataset"):
    """``(training part, held-out part or None)`` of ``dataset`` for a model trained on ``n_train`` of its
    trajectories: all of them, or ``dataset.split(f, seed=0)`` as examples/lpt_d4rl.py ``--heldout-fraction f``
    does (the same split gives back the training part, whose rows the stored chains follow).

    Raises:
        ValueError: ``n_train`` is neither ``len(dataset)`` nor a split of it.
    """
    if len(dataset) == n_train:
        return dataset, None
    if not 0 < n_train < len(dataset) - 1:
        raise ValueError(f"the checkpoint was trained on {n_train} trajectories, {name} has "
                         f"{len(dataset)}: not this dataset nor a split of it")
    return dataset.split((len(dataset) - n_train) / len(dataset), seed=0)


def make_actor(loss: LPTLoss, cfg: LPTConfig, *, target_return: float, guidance_weight: float | None = None,
               plan_start: PlanStart | None = None) -> LPTActor:
    """An eval-mode :class:`LPTActor` sharing the loss module's prior, generator and return head, with the
    config's planning sampler (``plan_langevin_steps``, ``plan_step_size``, ``guidance_weight`` unless given).

    ``plan_start``: where plans start (:meth:`PlanStart.from_config <torchrl_lpt.planning.PlanStart.from_config>`
    for the run's ``plan_init``); None: noise.
    """
    actor = LPTActor(
        loss.prior, loss.trajectory_generator, loss.return_head, target_return=target_return,
        guidance_weight=cfg.guidance_weight if guidance_weight is None else guidance_weight,
        langevin_steps=cfg.plan_langevin_steps, langevin_step_size=cfg.plan_step_size,
        plan_start=PlanStart("noise") if plan_start is None else plan_start,
    )
    return actor.eval()
