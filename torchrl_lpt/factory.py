"""Builds LPT's parts from a dataset's spec and an :class:`~torchrl_lpt.config.LPTConfig`: one factory for
the library (:func:`~torchrl_lpt.train.train`, :func:`~torchrl_lpt.checkpoint.load_checkpoint`), the
examples and the benchmarks.

* :func:`dataset_spec` -- what a model needs from its training data (sizes, normalisation, source).
* :func:`make_lpt_modules` -- prior ``U_alpha``, trajectory generator ``p_beta`` and return head
  ``p_gamma``; :func:`build_loss` -- the three inside an :class:`~torchrl_lpt.LPTLoss` (the loss owns
  them, so ``loss.state_dict()`` is the model).
* :func:`make_optimizer` / :func:`make_scheduler` -- AdamW and the linear warm-up / decay schedule.
* :func:`resolve_target` / :func:`best_chain` / :func:`make_actor` -- the planning target ``y``, the
  plan's warm start, and the :class:`~torchrl_lpt.actor.LPTActor` sharing the loss's modules.
"""
from __future__ import annotations

import math
import warnings

import torch
from torch import nn

from .actor import LPTActor
from .config import LPTConfig
from .langevin import crop_batch, posterior_chains
from .modules import make_prior, make_return_head, make_trajectory_generator
from .objectives import LPTLoss

__all__ = [
    "MODEL_FIELDS",
    "dataset_spec",
    "make_lpt_modules",
    "return_scale",
    "build_loss",
    "make_optimizer",
    "make_scheduler",
    "resolve_target",
    "best_chain",
    "chain_bank",
    "nearest_return_rows",
    "posterior_bank",
    "plan_starts",
    "make_actor",
    "first_observations",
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
        latent_init=cfg.latent_init, attention=cfg.attention,
        **generator_kwargs,
    )
    scale = return_scale(spec, cfg)
    warn_far_return_scale(scale, spec)
    head = make_return_head(latent, hidden=cfg.return_hidden, sigma=cfg.return_sigma,
                            return_loc=spec["return_loc"], return_scale=scale)
    return prior, gen, head


# A return scale this many times larger or smaller than the returns' spread is a slip, not a choice:
# the return term then either drowns the trajectory term or says nothing about z.
FAR_RETURN_SCALE = 10.0


def warn_far_return_scale(scale: float, spec: dict) -> None:
    """Warn when the return head's ``scale`` is over :data:`FAR_RETURN_SCALE` times the training returns'
    standard deviation, or under a :data:`FAR_RETURN_SCALE`-th of it (``spec["return_std"]``, data units)."""
    std = spec.get("return_std")
    if not std or not scale:
        return
    ratio = scale / std
    if ratio > FAR_RETURN_SCALE or ratio < 1 / FAR_RETURN_SCALE:
        warnings.warn(
            f"return_scale {scale:g} is {ratio:.3g}x the training returns' standard deviation {std:g} "
            f"(data {spec.get('source', '?')!r}): the return head's sigma (return_sigma, in units of the scale) is "
            f"then far from the returns' spread. Set return_scale to a number near {std:.3g} (or 'std') unless this "
            "is the paper's setting you mean to reproduce", UserWarning, stacklevel=3)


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
                   return_weight=cfg.return_weight, **loss_kwargs)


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


def resolve_target(target, cfg: LPTConfig, spec: dict, ref_scores=None) -> float:
    """The planning target ``y`` in data units.

    Args:
        target: a number; ``None`` (the dataset's max return, ``"data_max"``: a return the data
            reached keeps the plan on the posteriors' manifold); or one of ``"env_target"`` (the
            preset's official target), ``"data_max"``, ``"ref_max"``.
    """
    if target is None:
        target = "data_max"
    if isinstance(target, str):
        if target == "env_target":
            if cfg.env_target is None:
                raise ValueError(f"target 'env_target': preset {cfg.name!r} has no env_target")
            target = cfg.env_target
        elif target == "data_max":
            target = spec["return_max"]
        elif target == "ref_max":
            if ref_scores is None:
                raise ValueError("target 'ref_max': the dataset carries no reference scores")
            target = ref_scores[1]
        else:
            try:
                target = float(target)
            except ValueError:
                raise ValueError(f"target return {target!r} is not a number nor one of "
                                 "'env_target', 'data_max', 'ref_max'") from None
    target = float(target)
    if not math.isfinite(target):
        raise ValueError(f"target return must be finite, got {target!r}")
    return target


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


def best_chain(chains: dict, returns: torch.Tensor) -> torch.Tensor | None:
    """The stored chain ``[*latent_shape]`` of the highest-return trajectory that has one (official plan init)."""
    valid = chains["z0_chain_valid"].bool()
    if not valid.any():
        return None
    masked = torch.where(valid, returns.float(), torch.full_like(returns.float(), -float("inf")))
    return chains["z0_chain"][int(masked.argmax())].clone()


def chain_bank(chains: dict, returns: torch.Tensor, first_obs: torch.Tensor | None = None) -> tuple | None:
    """``(z0 [M, *latent_shape], returns [M])``: the stored chains of the trajectories that have one, with
    their returns -- the ``plan_bank`` of ``plan_init="posteriors"``; None when no chain is stored yet.
    With ``first_obs`` (``[N, obs_dim]``, the trajectories' first observations, as ``returns``) a third entry, their
    rows: the bank of ``plan_bank_start_k``."""
    valid = chains["z0_chain_valid"].bool().reshape(-1)
    if tuple(returns.shape) != (len(valid),):
        raise ValueError(f"chain_bank: {len(valid)} chains but returns of shape {tuple(returns.shape)}")
    if first_obs is not None and (first_obs.ndim != 2 or len(first_obs) != len(valid)):
        raise ValueError(f"chain_bank: {len(valid)} chains but first_obs of shape {tuple(first_obs.shape)} "
                         f"(want [{len(valid)}, obs_dim])")
    if not valid.any():
        return None
    bank = chains["z0_chain"][valid].clone(), returns[valid].float().clone()
    return bank if first_obs is None else (*bank, first_obs[valid].float().clone())


def first_observations(dataset, rows: torch.Tensor | None = None) -> torch.Tensor:
    """``[len(rows), obs_dim]``: the first observation of each trajectory ``rows`` of ``dataset`` (all by default),
    where :class:`~torchrl_lpt.LPTActor`'s ``plan_bank_start_k`` measures how near an episode starts."""
    obs = dataset.data["observation"] if rows is None else dataset.data["observation"][rows]
    return obs[:, 0].reshape(len(obs), -1).float().clone()


def nearest_return_rows(returns: torch.Tensor, targets, k: int) -> torch.Tensor:
    """Row indices of the ``k`` returns nearest each of ``targets``: nearest first, target by target, each row once."""
    returns = returns.float()
    rows = []
    for y in torch.as_tensor(targets, dtype=torch.float32).reshape(-1).tolist():
        rows += [r for r in torch.argsort((returns - y).abs())[:k].tolist() if r not in rows]
    return torch.tensor(rows, dtype=torch.long)


def posterior_bank(loss: LPTLoss, dataset, targets, k: int = 16, *, n_steps: int = 30,
                   seed: int = 0, starts: bool = False) -> tuple:
    """``(z0 [M, *latent_shape], returns [M])``: fresh posteriors ``z0 ~ p(z0 | tau, y_tau)`` (``n_steps`` Langevin
    steps from noise, the modules as they are now) of the ``k`` trajectories of ``dataset`` whose returns are
    nearest each of ``targets`` (the union, ``M <= k * len(targets)``) -- the ``plan_bank`` of
    ``plan_init="posteriors"`` with ``plan_bank="fresh"``. ``starts=True`` adds a third entry, the trajectories'
    first observations ``[M, obs_dim]`` (:func:`first_observations`), for ``plan_bank_start_k``."""
    targets = torch.as_tensor(targets, dtype=torch.float32).reshape(-1)
    if len(targets) == 0 or not torch.isfinite(targets).all():
        raise ValueError(f"posterior_bank: targets must be finite numbers, at least one, got {targets.tolist()}")
    if k < 1 or n_steps < 1:
        raise ValueError(f"posterior_bank: k and n_steps must be >= 1, got {k} and {n_steps}")
    rows = nearest_return_rows(dataset.returns, targets, k)
    keys = loss.tensor_keys
    batch = crop_batch(dataset.data[rows].exclude(keys.chain, keys.chain_valid), keys.mask,
                       (keys.observation, keys.action, keys.action_mask, keys.mask))
    z0, _, _ = posterior_chains(loss, batch, n_chains=1, n_steps=n_steps, generator=torch.Generator().manual_seed(seed))
    bank = z0[0].detach(), dataset.returns.float()[rows].clone()
    return (*bank, first_observations(dataset, rows)) if starts else bank


def plan_starts(cfg: LPTConfig, chains: dict, returns: torch.Tensor, *, loss: LPTLoss | None = None,
                dataset=None, targets=None) -> dict:
    """Where ``cfg.plan_init`` starts the plans: ``{"init_chain": ..., "plan_bank": ...}`` (the one ``plan_init``
    uses, the other None), for :func:`make_actor` and (as ``plan_init=``, ``plan_bank=``)
    :func:`~torchrl_lpt.diagnostics.diagnose_dataset`. ``plan_init="chain"``: the best training trajectory's chain;
    ``"posteriors"``: the bank of ``cfg.plan_bank`` -- ``"fresh"`` (:func:`posterior_bank` of the training
    ``dataset`` for ``targets``, with ``loss``) or ``"chains"`` (:func:`chain_bank`)."""
    bank, near_start = None, cfg.plan_init == "posteriors" and cfg.plan_bank_start_k > 0
    if cfg.plan_init == "posteriors" and cfg.plan_bank == "chains":
        if near_start and dataset is None:
            raise ValueError("plan_starts: plan_bank_start_k draws near the episode's start: pass dataset= (the "
                             "training data, whose first observations the bank keeps)")
        bank = chain_bank(chains, returns, first_observations(dataset) if near_start else None)
    elif cfg.plan_init == "posteriors":
        if loss is None or dataset is None or targets is None:
            raise ValueError("plan_starts: plan_bank='fresh' infers the posteriors of the trajectories near the "
                             "targets: pass loss=, dataset= (the training data) and targets=")
        bank = posterior_bank(loss, dataset, targets, cfg.plan_bank_k, starts=near_start)
    return {"init_chain": best_chain(chains, returns) if cfg.plan_init == "chain" else None, "plan_bank": bank}


def make_actor(loss: LPTLoss, cfg: LPTConfig, *, target_return: float, guidance_weight: float | None = None,
               init_chain: torch.Tensor | None = None, plan_bank: tuple | None = None,
               plan_init: str | None = None) -> LPTActor:
    """An eval-mode :class:`LPTActor` sharing the loss module's prior, generator and return head.

    ``plan_init="chain"`` without an ``init_chain`` and ``"posteriors"`` without a ``plan_bank``
    (:func:`chain_bank`) fall back to noise: before any chain is stored, e.g. an evaluation at step 0.
    """
    plan_init = plan_init or cfg.plan_init
    if (plan_init == "chain" and init_chain is None) or (plan_init == "posteriors" and plan_bank is None):
        plan_init = "noise"
    actor = LPTActor(
        loss.prior, loss.trajectory_generator, loss.return_head, target_return=target_return,
        guidance_weight=cfg.guidance_weight if guidance_weight is None else guidance_weight,
        langevin_steps=cfg.plan_langevin_steps, langevin_step_size=cfg.plan_step_size,
        plan_init=plan_init, init_chain=init_chain if plan_init == "chain" else None,
        plan_bank=plan_bank if plan_init == "posteriors" else None, plan_bank_k=cfg.plan_bank_k,
        plan_bank_start_k=cfg.plan_bank_start_k if plan_init == "posteriors" else 0,
    )
    return actor.eval()
