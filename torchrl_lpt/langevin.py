"""Short-run Langevin dynamics over ``z0`` (paper eq. Langevin), used by training and planning.

    z0 <- z0 + s * grad_{z0} log pi(z0) + sqrt(2 s) * eps,    eps ~ N(0, I)

Gradients are taken with respect to ``z0`` only (``torch.autograd.grad`` on
``z0``: parameters accumulate nothing) and no graph is kept across steps.

Step size: ``s`` is the paper's, in the update above. The paper's tables say "0.3",
which is the official code's step in its own parametrisation
``z0 <- z0 + s'^2/2 grad + s' eps``; the same update here is ``s = 0.3^2 / 2 = 0.045``
(:data:`OFFICIAL_LANGEVIN_STEP`), the default of :class:`~torchrl_lpt.LPTLoss`,
:func:`infer_plan`, :class:`~torchrl_lpt.LPTActor` and the presets. Planning takes
:data:`PLAN_LANGEVIN_STEPS` = 20 steps (official code).

Targets ``log pi``:

* learning, ``log p(z0 | tau, y)`` = ``log p0(z0) + log p_gamma(y | U(z0)) +
  sum_t log p_beta(a_t | ..., U(z0))`` — built by :class:`~torchrl_lpt.objectives.LPTLoss`;
* planning, ``log p0(z0) + w * log p_gamma(y | U(z0))`` — :func:`plan_log_prob`
  (``w`` = ``guidance_weight``; ``w > 1`` is the paper's LPT-EI).
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Callable, Iterator

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from .modules.wiring import find_part, output_key, single_in_key

__all__ = ["langevin_sample", "LangevinResult", "RowChunks", "standard_normal_log_prob", "plan_log_prob", "infer_plan",
           "check_plan_target", "posterior_chains", "crop_batch", "MAX_TARGET_SCALES",
           "OFFICIAL_LANGEVIN_STEP", "PLAN_LANGEVIN_STEPS"]

OFFICIAL_LANGEVIN_STEP = 0.3**2 / 2  # the tables' 0.3 in the official parametrisation: s = 0.045
PLAN_LANGEVIN_STEPS = 20  # Algorithm 2's N (official code)

# A planning target farther than this many return scales from return_loc is beyond any data the
# return head was fit on (official scales put data returns within a few units); its guidance
# gradient grows with the distance and throws z0 far out of the prior (|z0| ~ 1e5 at y = 1e6).
MAX_TARGET_SCALES = 100.0


class RowChunks:
    """``z0 -> log pi(z0)`` ``[B]`` as independent row chunks: ``parts`` is ``[(rows, log_pi_rows)]``, where
    ``rows`` (slices, or index tensors in any order) cover ``0..B`` once. Where each row's value depends on
    its own row only (the trajectories of a batch, given their ``z0``), :func:`langevin_sample` takes the
    gradient chunk by chunk, so autograd holds one chunk's graph at a time; the values and gradients are
    the same as of the whole batch, in the batch's row order."""

    def __init__(self, parts: list[tuple[slice | torch.Tensor, Callable[[torch.Tensor], torch.Tensor]]]):
        self.parts = parts
        # index tensors (length groups) come in the groups' order: the inverse permutation puts rows back
        self._inverse = None
        if any(isinstance(rows, torch.Tensor) for rows, _ in parts):
            self._inverse = torch.argsort(torch.cat([rows for rows, _ in parts]))

    def restore(self, values: list[torch.Tensor]) -> torch.Tensor:
        """The parts' values (concatenated in the parts' order) in the batch's row order."""
        out = torch.cat(values)
        return out if self._inverse is None else out[self._inverse.to(out.device)]

    def __call__(self, z0: torch.Tensor) -> torch.Tensor:
        return self.restore([fn(z0[rows]) for rows, fn in self.parts])


def _value_and_grad(log_prob_fn, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(log pi(z) detached, grad_z log pi(z))``; a :class:`RowChunks` target one chunk at a time."""
    parts = log_prob_fn.parts if isinstance(log_prob_fn, RowChunks) else [(slice(None), log_prob_fn)]
    values, grads = [], []
    for rows, fn in parts:
        zc = z[rows].detach().requires_grad_(True)
        with torch.enable_grad():
            lp = fn(zc)
            (grad,) = torch.autograd.grad(lp.sum(), zc)
        values.append(lp.detach())
        grads.append(grad)
    if not isinstance(log_prob_fn, RowChunks):
        return values[0], grads[0]
    return log_prob_fn.restore(values), log_prob_fn.restore(grads)  # one part too: its rows may be reordered


@dataclass
class LangevinResult:
    z0: torch.Tensor  # [B, *latent_shape], detached
    log_prob_init: torch.Tensor  # [B], log pi at the starting point (detached)
    log_prob_final: torch.Tensor | None = None  # [B], log pi at the returned z0, if asked for


def standard_normal_log_prob(z0: torch.Tensor, latent_ndim: int = 2) -> torch.Tensor:
    """``log N(z0; 0, I)`` up to a constant, summed over the last ``latent_ndim`` dims."""
    return -0.5 * z0.pow(2).flatten(-latent_ndim).sum(-1)


@contextlib.contextmanager
def frozen_parameters(*modules: torch.nn.Module) -> Iterator[None]:
    """Turn ``requires_grad`` off for the modules' trainable parameters, and back on after.

    The sampler needs gradients for ``z0`` only; with frozen parameters autograd also
    keeps none of the tensors that parameter gradients would need.
    """
    trainable = list({id(p): p for m in modules for p in m.parameters() if p.requires_grad}.values())
    try:
        for p in trainable:
            p.requires_grad_(False)
        yield
    finally:
        for p in trainable:
            p.requires_grad_(True)


def in_training(module: torch.nn.Module) -> bool:
    """Whether ``module`` or any of its submodules is in train mode (a walk over ``_modules``, no ``.modules()``
    generator: ~0.4 us per submodule, what the actor can afford at every step)."""
    stack = [module]
    pop, extend = stack.pop, stack.extend
    while stack:
        m = pop()
        if m is None:  # a submodule slot registered as None
            continue
        if m.training:
            return True
        extend(m._modules.values())
    return False


@contextlib.contextmanager
def eval_mode(*modules: torch.nn.Module) -> Iterator[None]:
    """The modules in eval mode (no dropout) for the block, then each back in the mode it had.

    Only a module with some submodule in train mode is switched (``train()`` walks and sets every
    submodule, ~10 us each: 2 ms per call for the hopper model); one all in eval already is left alone,
    which is what switching it and back would give.
    """
    switched = [(m, m.training) for m in modules if in_training(m)]
    try:
        for m, _ in switched:
            m.eval()
        yield
    finally:
        for m, mode in switched:
            m.train(mode)


def langevin_sample(
    log_prob_fn: Callable[[torch.Tensor], torch.Tensor],
    z0: torch.Tensor,
    *,
    n_steps: int,
    step_size: float,
    noise: bool = True,
    grad_clip: float | None = None,
    steps_per_sample: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
    final_log_prob: bool = False,
) -> LangevinResult:
    """Run ``n_steps`` of Langevin dynamics on ``log_prob_fn`` from ``z0``.

    Args:
        log_prob_fn: ``[B, *latent_shape] -> [B]`` unnormalised log density (a :class:`RowChunks` is
            differentiated one chunk at a time).
        z0: ``[B, *latent_shape]`` starting point (e.g. a persistent chain or noise).

    Keyword Args:
        n_steps: ``N``. step_size: ``s``. noise: add ``sqrt(2 s) eps`` (off = gradient ascent).
        grad_clip: if set, each sample's gradient is rescaled to at most this L2 norm
            (a stabiliser for long trajectories; None = the paper's plain update).
        steps_per_sample: ``[B]`` int; sample ``i`` only moves during its first
            ``steps_per_sample[i]`` steps (persistent chains need fewer steps than
            chains started from noise). Defaults to ``n_steps`` for all.
        generator: optional RNG for the noise.
        final_log_prob: also evaluate ``log pi`` at the result (one extra forward, no graph).
    """
    if n_steps < 0 or step_size <= 0:
        raise ValueError(f"need n_steps >= 0 and step_size > 0, got {n_steps}, {step_size}")
    z = z0.detach()
    lp_init = None
    view = (-1,) + (1,) * (z.ndim - 1)
    for k in range(n_steps):
        lp, grad = _value_and_grad(log_prob_fn, z)
        if lp_init is None:
            lp_init = lp
        if grad_clip is not None:
            norm = grad.flatten(1).norm(dim=1).view(view)
            grad = grad * (grad_clip / norm.clamp_min(grad_clip))
        step = step_size * grad
        if noise:
            eps = torch.randn(z.shape, generator=generator, device=z.device, dtype=z.dtype)
            step = step + (2 * step_size) ** 0.5 * eps
        if steps_per_sample is not None:
            step = step * (k < steps_per_sample).view(view).to(step.dtype)
        z = z.detach() + step
    lp_final = None
    if lp_init is None or final_log_prob:
        with torch.no_grad():
            lp_final = log_prob_fn(z)
        lp_init = lp_final if lp_init is None else lp_init
    return LangevinResult(z0=z.detach(), log_prob_init=lp_init, log_prob_final=lp_final)


def plan_log_prob(
    prior: TensorDictModuleBase,
    return_head: torch.nn.Module,
    y: torch.Tensor,
    guidance_weight: float = 1.0,
    *,
    z0_key: NestedKey | None = None,
    z_key: NestedKey = "z",
    return_pred_key: NestedKey | None = None,
) -> Callable[[torch.Tensor], torch.Tensor]:
    """Planning target ``z0 -> log p0(z0) + w * log p_gamma(y | U_alpha(z0))``, ``[B]``.

    Args:
        prior: ``TensorDictModule`` ``z0 -> z``.
        return_head: a ``TensorDictModuleBase`` reading the prior's latent and writing
            ``return_pred_key`` (default: its last out-key), with a
            ``prediction_log_prob(return_pred, y)`` part inside (e.g. :func:`make_return_head`,
            or a ``TensorDictSequential`` around a :class:`ReturnHead`): it is run by keys.
            A plain module with ``log_prob(y, z) -> [B]`` also works (then ``z_key`` is the
            prior's output read).
        y: ``[B]`` desired returns (data units).
    """
    z0_key = single_in_key(prior, "prior") if z0_key is None else z0_key
    if isinstance(return_head, TensorDictModuleBase):
        likelihood = find_part(return_head, "prediction_log_prob", "return_head", "the return likelihood")
        pred_key = output_key(return_head, return_pred_key, "return_head")

        def log_prob(z0: torch.Tensor) -> torch.Tensor:
            td = return_head(prior(TensorDict({z0_key: z0}, batch_size=z0.shape[:1])))
            return standard_normal_log_prob(z0) + guidance_weight * likelihood.prediction_log_prob(td.get(pred_key), y)

        return log_prob

    def log_prob(z0: torch.Tensor) -> torch.Tensor:
        z = prior(TensorDict({z0_key: z0}, batch_size=z0.shape[:1]))[z_key]
        return standard_normal_log_prob(z0) + guidance_weight * return_head.log_prob(y, z)

    return log_prob


def check_plan_target(y, return_loc: float = 0.0, return_scale: float = 1.0) -> None:
    """Raise ``ValueError`` unless every target in ``y`` is finite and within
    ``return_loc +- MAX_TARGET_SCALES * return_scale`` (data units)."""
    y = torch.as_tensor(y, dtype=torch.float64).reshape(-1)
    if not torch.isfinite(y).all():
        raise ValueError(f"target return y must be finite, got {y.tolist()}")
    lo, hi = return_loc - MAX_TARGET_SCALES * return_scale, return_loc + MAX_TARGET_SCALES * return_scale
    far = ((y < lo) | (y > hi)).nonzero().flatten().tolist()
    if far:
        raise ValueError(
            f"target return y={y[far[0]].item():g} is {abs(y[far[0]].item() - return_loc) / return_scale:.3g} return "
            f"scales from the data (return_loc={return_loc:g}, return_scale={return_scale:g}); planning accepts "
            f"[{lo:g}, {hi:g}]. Aim near the data's best returns, and plan with guidance_weight > 1 (LPT-EI) "
            "to exploit."
        )


def infer_plan(
    prior: TensorDictModuleBase,
    return_head: torch.nn.Module,
    y: torch.Tensor,
    latent_shape,
    *,
    guidance_weight: float = 1.0,
    n_steps: int = PLAN_LANGEVIN_STEPS,
    step_size: float = OFFICIAL_LANGEVIN_STEP,
    noise: bool = True,
    z0_init: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
    return_pred_key: NestedKey | None = None,
) -> torch.Tensor:
    """Algorithm 2's plan: ``z0 ~ p(z0 | y)^w`` by Langevin, from noise or ``z0_init``. Returns ``[B, *latent_shape]``.

    ``return_head`` as in :func:`plan_log_prob`. ``z0`` is made in the dtype of the
    prior's parameters (float64 after ``.double()``).

    Raises:
        ValueError: a target ``y`` ``[B]`` (data units) that is not finite or is more than
            :data:`MAX_TARGET_SCALES` return scales from the head's ``return_loc``
            (:func:`check_plan_target`).
        FloatingPointError: the chain left the floating-point range (step size too large).
    """
    dtype = next((p.dtype for p in prior.parameters()), None) or next(
        (p.dtype for p in return_head.parameters()), torch.get_default_dtype())
    y = torch.as_tensor(y).to(dtype).reshape(-1)
    try:
        part = find_part(return_head, "return_loc", "return_head", "")
        loc, scale = part.return_loc, getattr(part, "return_scale", None)
    except TypeError:
        loc = scale = None
    if loc is not None and scale is not None:
        check_plan_target(y, float(loc), float(scale))
    else:
        check_plan_target(y, 0.0, float("inf"))  # finiteness only: the head's normalisation is unknown
    if z0_init is None:
        z0_init = torch.randn((y.shape[0], *latent_shape), generator=generator, device=y.device, dtype=dtype)
    target = plan_log_prob(prior, return_head, y.to(z0_init.device), guidance_weight, return_pred_key=return_pred_key)
    with frozen_parameters(prior, return_head):
        z0 = langevin_sample(target, z0_init, n_steps=n_steps, step_size=step_size, noise=noise,
                             generator=generator).z0
    if not torch.isfinite(z0).all():
        raise FloatingPointError(
            f"planning diverged: z0 is not finite after {n_steps} Langevin steps of size {step_size:g} "
            f"(w={guidance_weight:g}); lower the step size (plan_step_size) or the number of steps"
        )
    return z0


def crop_batch(batch: TensorDictBase, mask_key="mask", step_keys=None) -> TensorDictBase:
    """A shallow copy of a padded batch of trajectories ``[B, H_max, ...]`` cut to its longest one.

    ``step_keys`` (keys with a time dim 1; nested keys fine) defaults to the contract's
    :data:`~torchrl_lpt.data.sampling.STEP_KEYS`.
    """
    from .data.sampling import STEP_KEYS

    longest = int(batch.get(mask_key).sum(-1).max())
    out = batch.clone(False)
    present = set(out.keys(True))
    for key in STEP_KEYS if step_keys is None else step_keys:
        if key in present:
            out.set(key, out.get(key)[:, :longest])
    return out


def posterior_chains(loss, batch: TensorDictBase, *, n_chains: int = 2, n_steps: int = 30,
                     step_size: float | None = None, generator: torch.Generator | None = None,
                     on_chain: Callable[[], None] | None = None):
    """``n_chains`` independent Langevin chains on ``p(z0 | tau, y)`` from noise.

    Returns ``(z0 [n_chains, B, *latent_shape], energy_start [B], energy_end [B])``; the
    energies (``-log p(z0 | tau, y)`` up to a constant) are averaged over chains. The
    modules run in eval mode with frozen parameters, as in :meth:`LPTLoss.sample_posterior`.
    ``on_chain()``, when given, runs after each chain (a progress bar's update).
    """
    B = batch.batch_size[0]
    step_size = loss.langevin_step_size if step_size is None else step_size
    modules = (loss.prior, loss.trajectory_generator, loss.return_head)
    z0s, e0, e1 = [], 0.0, 0.0
    with eval_mode(*modules), frozen_parameters(*modules):
        target = loss.log_posterior(batch)
        for _ in range(n_chains):
            init = torch.randn((B, *loss.latent_shape), generator=generator)
            res = langevin_sample(target, init, n_steps=n_steps, step_size=step_size,
                                  grad_clip=loss.langevin_grad_clip, generator=generator, final_log_prob=True)
            z0s.append(res.z0)
            e0 = e0 - res.log_prob_init / n_chains
            e1 = e1 - res.log_prob_final / n_chains
            if on_chain is not None:
                on_chain()
    return torch.stack(z0s), e0, e1
