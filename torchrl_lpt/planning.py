"""Where a plan aims and where it starts: the target ``y`` and the start of Algorithm 2's Langevin chain.

Planning infers ``z0 ~ p(z0 | y)^w`` by ``N`` Langevin steps (:func:`~torchrl_lpt.langevin.infer_plan`) from a
start ``z0_init``. This module decides that start, once, for the actor, the diagnostics and the scripts:

* :func:`resolve_target` -- the target ``y`` a run plans for (data units); :func:`check_target` -- the one
  finiteness check of a target, wherever one enters.
* :class:`PlanBank` -- posterior ``z0`` of training trajectories, their returns and (optionally) their first
  observations: what ``plan_init="posteriors"`` draws from. Made from the stored chains
  (:meth:`PlanBank.from_chains`) or from fresh posteriors (:meth:`PlanBank.infer`), checked where it is made.
* :class:`PlanStart` -- where plans start (``plan_init``): noise (the paper), one stored chain (the official
  code's best training trajectory), or a draw from a bank (``k`` nearest returns, ``start_k`` nearest starts
  among them); checked where it is made. :meth:`PlanStart.from_config` gives a run's.
* :func:`draw_starts` -- the one draw of each plan's ``z0_init`` from a :class:`PlanStart`.

Why a bank: under the model ``p(z0 | y) = E_{tau ~ p(tau | y)} p(z0 | tau, y)``, so a posterior of a training
trajectory that earned about ``y`` is a sample of the plan for ``y`` taken from the data, where the generator was
trained (docs/model.md, "Plans that start from the posteriors near the target").
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from .config import check_bank_options
from .langevin import check_plan_target, crop_batch, posterior_chains

__all__ = ["PLAN_INITS", "DEFAULT_BANK_K", "resolve_target", "check_target", "PlanBank",
           "PlanStart", "draw_starts", "best_chain", "first_observations", "nearest_return_rows"]

PLAN_INITS = ("noise", "chain", "posteriors")
DEFAULT_BANK_K = 16  # bank rows nearest the target a plan is drawn among (LPTConfig.plan_bank_k's default)


# ----------------------------------------------------------------------------- the target y
def check_target(y, name: str = "target return") -> torch.Tensor:
    """``y`` as a float32 tensor, or ``ValueError`` naming ``name`` when a value is not finite."""
    try:
        check_plan_target(y, 0.0, float("inf"))  # finiteness only: no return scale to measure against here
    except ValueError as err:
        raise ValueError(f"{name}: {err}") from None
    return torch.as_tensor(y, dtype=torch.float32)


def resolve_target(target, cfg, spec: dict, ref_scores=None) -> float:
    """The planning target ``y`` in data units.

    Args:
        target: a number (or its string); ``None`` (the dataset's max return, ``"data_max"``: a return the data
            reached keeps the plan on the posteriors' manifold); or one of ``"env_target"`` (the preset's
            official target, ``cfg.env_target``), ``"data_max"`` (``spec["return_max"]``), ``"ref_max"``
            (``ref_scores[1]``).
        cfg: the run's :class:`~torchrl_lpt.config.LPTConfig`.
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
    check_target(target)
    return target


# ----------------------------------------------------------------------------- the bank
def nearest_return_rows(returns: torch.Tensor, targets, k: int) -> torch.Tensor:
    """Row indices of the ``k`` returns nearest each of ``targets``: nearest first, target by target, each row once."""
    returns = returns.float()
    rows = []
    for y in torch.as_tensor(targets, dtype=torch.float32).reshape(-1).tolist():
        rows += [r for r in torch.argsort((returns - y).abs())[:k].tolist() if r not in rows]
    return torch.tensor(rows, dtype=torch.long)


def first_observations(dataset, rows: torch.Tensor | None = None) -> torch.Tensor:
    """``[len(rows), obs_dim]``: the first observation of each trajectory ``rows`` of ``dataset`` (all by default),
    where ``plan_bank_start_k`` measures how near an episode starts."""
    obs = dataset.data["observation"] if rows is None else dataset.data["observation"][rows]
    return obs[:, 0].reshape(len(obs), -1).float().clone()


def best_chain(chains: dict, returns: torch.Tensor) -> torch.Tensor | None:
    """The stored chain ``[*latent_shape]`` of the highest-return trajectory that has one (the official plan
    init); None when no chain is stored yet."""
    valid = chains["z0_chain_valid"].bool()
    if not valid.any():
        return None
    masked = torch.where(valid, returns.float(), torch.full_like(returns.float(), -float("inf")))
    return chains["z0_chain"][int(masked.argmax())].clone()


@dataclass(frozen=True, eq=False)
class PlanBank:
    """Posterior ``z0`` of ``M`` training trajectories with their returns: what ``plan_init="posteriors"`` draws
    plan starts from.

    Args:
        z0: ``[M >= 1, *latent_shape]`` posterior samples (finite).
        returns: ``[M]`` their trajectories' returns (data units, finite).
        first_obs: ``[M, obs_dim]`` their trajectories' first observations (finite), for draws near the
            episode's start (``plan_bank_start_k``); None without.

    The tensors are stored as detached float32 copies. Build one with :meth:`from_chains` (the stored training
    chains) or :meth:`infer` (fresh posteriors of the trajectories near the targets).
    """

    z0: torch.Tensor
    returns: torch.Tensor
    first_obs: torch.Tensor | None = None

    def __post_init__(self):
        z0, returns = torch.as_tensor(self.z0), torch.as_tensor(self.returns)
        if z0.ndim < 2 or len(z0) == 0:
            raise ValueError(f"PlanBank: z0 must be [M >= 1, *latent_shape], got {tuple(z0.shape)}")
        if not torch.isfinite(z0.float()).all():
            raise ValueError("PlanBank: z0 holds non-finite values")
        if tuple(returns.shape) != (len(z0),) or not torch.isfinite(returns.float()).all():
            raise ValueError(f"PlanBank: returns must be [{len(z0)}] finite numbers (one per z0), got "
                             f"{returns.tolist() if returns.numel() <= 8 else f'shape {tuple(returns.shape)}'}")
        object.__setattr__(self, "z0", z0.detach().float().clone())
        object.__setattr__(self, "returns", returns.detach().float().clone())
        if self.first_obs is not None:
            first = torch.as_tensor(self.first_obs)
            if first.ndim != 2 or len(first) != len(z0) or not torch.isfinite(first.float()).all():
                raise ValueError(f"PlanBank: first_obs must be [{len(z0)}, obs_dim] finite (each trajectory's first "
                                 f"observation), got {tuple(first.shape)}")
            object.__setattr__(self, "first_obs", first.detach().float().clone())

    def __len__(self) -> int:
        return len(self.z0)

    def to(self, device) -> "PlanBank":
        """The bank on ``device``."""
        return PlanBank(self.z0.to(device), self.returns.to(device),
                        None if self.first_obs is None else self.first_obs.to(device))

    def rows(self, index: torch.Tensor) -> "PlanBank":
        """The bank of rows ``index`` only."""
        return PlanBank(self.z0[index], self.returns[index], None if self.first_obs is None else self.first_obs[index])

    @classmethod
    def from_chains(cls, chains: dict, returns: torch.Tensor,
                    first_obs: torch.Tensor | None = None) -> "PlanBank | None":
        """The stored chains (``{"z0_chain": [N, *latent_shape], "z0_chain_valid": [N]}``, a checkpoint's or
        :func:`~torchrl_lpt.chains.chain_columns`) of the trajectories that have one, with their ``returns`` ``[N]``
        and ``first_obs`` ``[N, obs_dim]`` (:func:`first_observations`) when given -- ``plan_bank="chains"``;
        None when no chain is stored yet."""
        valid = chains["z0_chain_valid"].bool().reshape(-1)
        if tuple(returns.shape) != (len(valid),):
            raise ValueError(f"PlanBank.from_chains: {len(valid)} chains but returns of shape {tuple(returns.shape)}")
        if first_obs is not None and (first_obs.ndim != 2 or len(first_obs) != len(valid)):
            raise ValueError(f"PlanBank.from_chains: {len(valid)} chains but first_obs of shape "
                             f"{tuple(first_obs.shape)} (want [{len(valid)}, obs_dim])")
        if not valid.any():
            return None
        return cls(chains["z0_chain"][valid], returns[valid], None if first_obs is None else first_obs[valid])

    @classmethod
    def infer(cls, loss, dataset, targets, k: int = DEFAULT_BANK_K, *, n_steps: int = 30, seed: int = 0,
              starts: bool = False) -> "PlanBank":
        """Fresh posteriors ``z0 ~ p(z0 | tau, y_tau)`` (``n_steps`` Langevin steps from noise, seeded, the loss's
        modules as they are now) of the ``k`` trajectories of ``dataset`` whose returns are nearest each of
        ``targets`` (the union: ``M <= k * len(targets)``) -- ``plan_bank="fresh"``. ``starts=True`` keeps their
        first observations (for ``plan_bank_start_k``)."""
        targets = check_target(targets, "PlanBank.infer: targets").reshape(-1)
        if len(targets) == 0:
            raise ValueError("PlanBank.infer: targets must hold at least one target return")
        if k < 1 or n_steps < 1:
            raise ValueError(f"PlanBank.infer: k and n_steps must be >= 1, got {k} and {n_steps}")
        rows = nearest_return_rows(dataset.returns, targets, k)
        keys = loss.tensor_keys
        batch = crop_batch(dataset.data[rows].exclude(keys.chain, keys.chain_valid), keys.mask,
                           (keys.observation, keys.action, keys.action_mask, keys.mask))
        z0, _, _ = posterior_chains(loss, batch, n_chains=1, n_steps=n_steps,
                                    generator=torch.Generator().manual_seed(seed))
        return cls(z0[0], dataset.returns[rows], first_observations(dataset, rows) if starts else None)


# ----------------------------------------------------------------------------- the start
def _count(value, name: str, least: int, note: str = "") -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < least:
        raise ValueError(f"{name} must be an int >= {least}{note}, got {value!r}")
    return value


@dataclass(frozen=True, eq=False)
class PlanStart:
    """Where each plan's Langevin chain starts (``plan_init``), checked once, here.

    Args:
        init: ``"noise"`` (the paper: ``z0_init ~ N(0, I)``), ``"chain"`` (every plan starts at ``chain``, e.g. the
            best training trajectory's stored chain, as the official code does) or ``"posteriors"`` (each plan starts
            at a row of ``bank`` drawn near its target, :func:`draw_starts`). None: ``"chain"`` with a ``chain``,
            ``"posteriors"`` with a ``bank``, else ``"noise"``.
        chain: ``[*latent_shape]``, with ``init="chain"`` only.
        bank: a :class:`PlanBank`, with ``init="posteriors"`` only.
        k: ``plan_bank_k``: a plan is drawn among the ``k`` bank rows whose returns are nearest its target
            (default :data:`DEFAULT_BANK_K`).
        start_k: ``plan_bank_start_k``: 0 (default), the draw knows the return only; ``N >= 1``, among those ``k``
            it is among the ``N`` whose first observation is nearest where the plan starts acting:
            ``p(z0 | y, s_0)`` rather than ``p(z0 | y)``, beyond the paper (docs/model.md). Needs the bank's
            ``first_obs``.
    """

    init: str | None = None
    chain: torch.Tensor | None = None
    bank: PlanBank | None = None
    k: int | None = None
    start_k: int = 0

    def __post_init__(self):
        init = self.init
        if init is None:
            init = "chain" if self.chain is not None else "posteriors" if self.bank is not None else "noise"
        if init not in PLAN_INITS:
            raise ValueError(f"plan_init must be 'noise', 'chain' or 'posteriors', got {init!r}")
        if isinstance(self.bank, (tuple, list)):
            raise TypeError(f"plan_bank must be a torchrl_lpt.planning.PlanBank, got a {type(self.bank).__name__}: "
                            "pass PlanBank(z0, returns) or PlanBank(z0, returns, first_obs), or build one with "
                            "PlanBank.infer(loss, dataset, [y]) / PlanBank.from_chains(chains, dataset.returns)")
        check_bank_options(init, bank=self.bank, k=self.k, start_k=self.start_k)
        if init == "posteriors":
            if not isinstance(self.bank, PlanBank):
                raise ValueError("plan_init='posteriors' needs plan_bank=PlanBank(z0 [M, *latent_shape], returns [M]), "
                                 "e.g. PlanBank.infer(loss, dataset, [y]) or PlanBank.from_chains(chains, "
                                 f"dataset.returns); got {type(self.bank).__name__}")
            k = _count(DEFAULT_BANK_K if self.k is None else self.k, "plan_bank_k", 1)
            start_k = _count(self.start_k, "plan_bank_start_k", 0, " (0: the draw knows the return only)")
            if start_k and self.bank.first_obs is None:
                raise ValueError(f"plan_bank_start_k={start_k} draws near the episode's start: the PlanBank needs "
                                 "first_obs [M, obs_dim], each trajectory's first observation (PlanBank.infer(..., "
                                 "starts=True), or from_chains(..., first_obs=first_observations(dataset)))")
            object.__setattr__(self, "k", k)
        if init == "chain":
            if self.chain is None:
                raise ValueError("plan_init='chain' needs init_chain [*latent_shape], e.g. best_chain(chains, returns)")
            chain = torch.as_tensor(self.chain)
            if not torch.isfinite(chain.float()).all():
                raise ValueError("init_chain holds non-finite values")
            object.__setattr__(self, "chain", chain.detach().float().clone())
        elif self.chain is not None:
            raise ValueError(f"init_chain is the start of plan_init='chain' only, got plan_init={init!r}")
        object.__setattr__(self, "init", init)

    @property
    def device(self) -> torch.device | None:
        """Where the chain or the bank lives (None for noise)."""
        held = self.chain if self.chain is not None else None if self.bank is None else self.bank.z0
        return None if held is None else held.device

    def to(self, device) -> "PlanStart":
        """The same start with its chain or bank on ``device``."""
        return PlanStart(self.init, None if self.chain is None else self.chain.to(device),
                         None if self.bank is None else self.bank.to(device), self.k, self.start_k)

    def fits(self, latent_shape, obs_dim: int) -> "PlanStart":
        """``self``, or ``ValueError`` where the chain or the bank does not fit a model of ``latent_shape`` that
        reads ``obs_dim`` observations."""
        latent_shape = tuple(latent_shape)
        if self.chain is not None and tuple(self.chain.shape) != latent_shape:
            raise ValueError(f"plan_init='chain' needs init_chain of shape {latent_shape}, "
                             f"got {tuple(self.chain.shape)}")
        if self.bank is not None:
            if tuple(self.bank.z0.shape[1:]) != latent_shape:
                raise ValueError(f"plan_bank's z0 must be [M >= 1, *{latent_shape}], got {tuple(self.bank.z0.shape)}")
            first = self.bank.first_obs
            if self.start_k and first.shape[1] != obs_dim:
                raise ValueError(f"plan_bank_start_k={self.start_k} measures how near two starts are: the PlanBank's "
                                 f"first_obs must be [{len(self.bank)}, {obs_dim}], got {tuple(first.shape)}")
        return self

    @classmethod
    def from_config(cls, cfg, chains: dict, returns: torch.Tensor, *, loss=None, dataset=None,
                    targets=None) -> "PlanStart":
        """``cfg.plan_init``'s start for a run (:class:`~torchrl_lpt.config.LPTConfig`): ``"chain"``, the best
        training trajectory's chain (:func:`best_chain` of ``chains``, ``returns``); ``"posteriors"``, the bank of
        ``cfg.plan_bank`` -- ``"fresh"`` (:meth:`PlanBank.infer` of the training ``dataset`` for ``targets``, with
        ``loss``) or ``"chains"`` (:meth:`PlanBank.from_chains`) -- with ``cfg.plan_bank_k`` and
        ``cfg.plan_bank_start_k``. Where nothing is stored yet (before the first chain, e.g. an evaluation at
        step 0), noise."""
        if cfg.plan_init == "chain":
            chain = best_chain(chains, returns)
            return cls("noise") if chain is None else cls("chain", chain=chain)
        if cfg.plan_init != "posteriors":
            return cls(cfg.plan_init)
        near = cfg.plan_bank_start_k > 0
        if cfg.plan_bank == "chains":
            if near and dataset is None:
                raise ValueError("PlanStart.from_config: plan_bank_start_k draws near the episode's start: pass "
                                 "dataset= (the training data, whose first observations the bank keeps)")
            bank = PlanBank.from_chains(chains, returns, first_observations(dataset) if near else None)
        else:
            if loss is None or dataset is None or targets is None:
                raise ValueError("PlanStart.from_config: plan_bank='fresh' infers the posteriors of the trajectories "
                                 "near the targets: pass loss=, dataset= (the training data) and targets=")
            bank = PlanBank.infer(loss, dataset, targets, cfg.plan_bank_k, starts=near)
        if bank is None:
            return cls("noise")
        return cls("posteriors", bank=bank, k=cfg.plan_bank_k, start_k=cfg.plan_bank_start_k)


def draw_starts(start: PlanStart, y, *, observation: torch.Tensor | None = None,
                normalize: Callable[[torch.Tensor], torch.Tensor] | None = None,
                generator: torch.Generator | None = None) -> torch.Tensor | None:
    """The start ``z0_init`` ``[n, *latent_shape]`` of each plan for targets ``y`` ``[n]``; None for
    ``init="noise"`` (:func:`~torchrl_lpt.langevin.infer_plan` then draws the noise, with its generator).

    ``"chain"``: the chain, for every plan. ``"posteriors"``: for each target, a bank row drawn at random (with
    ``generator``, a CPU one) among the ``start.k`` whose returns are nearest it (all of them when the bank holds
    fewer) -- a Monte-Carlo sample of ``p(z0 | y)``. With ``start.start_k = N >= 1``, among the ``N`` of those whose
    first observation is nearest (Euclidean, after ``normalize``: the actor passes the generator's
    ``normalize_observation``) ``observation`` ``[n, obs_dim]``, where each plan starts acting -- a sample of
    ``p(z0 | y, s_0)``. The result is on the bank's device.
    """
    if start.init == "noise":
        return None
    y = torch.as_tensor(y, dtype=torch.float32).reshape(-1)
    if start.init == "chain":
        return start.chain.expand(len(y), *start.chain.shape).clone()
    bank = start.bank
    y = y.to(bank.returns.device)
    k = min(start.k, len(bank))
    nearest = (bank.returns[None, :] - y[:, None]).abs().topk(k, dim=1, largest=False).indices  # [n, k]
    if start.start_k:
        obs_dim = bank.first_obs.shape[1]
        if observation is None or observation.numel() != len(y) * obs_dim:
            raise ValueError(f"plan_bank_start_k draws near each plan's start: pass observation= "
                             f"[{len(y)}, {obs_dim}], got {None if observation is None else tuple(observation.shape)}")
        normalize = normalize or (lambda x: x)
        first = normalize(bank.first_obs)
        obs = normalize(observation.reshape(len(y), -1).to(bank.first_obs)).float()
        start_distance = (first.float()[nearest] - obs[:, None]).norm(dim=-1)  # [n, k]
        near = start_distance.topk(min(start.start_k, k), dim=1, largest=False).indices
        nearest = nearest.gather(1, near)  # [n, start_k]: near y, and nearest the start among those
    pick = torch.randint(nearest.shape[1], (len(y), 1), generator=generator)  # on the CPU, as a CPU generator
    return bank.z0[nearest.gather(1, pick.to(nearest.device)).squeeze(1)].clone()
