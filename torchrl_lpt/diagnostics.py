"""Does the plan carry information? Posterior-collapse diagnostics for a trained LPT.

A latent-variable model with a strong autoregressive decoder can learn to ignore its
latent: the generator ``p_beta(a_t | s_{t-K+1:t}, a_{t-K+1:t-1}, z)`` then predicts
every action from the recent history alone, the posterior ``p(z0 | tau, y)`` is the
prior times the return term, and planning ``z ~ p(z0 | y)`` changes nothing about the
actions (LPT behaves like behaviour cloning). :func:`plan_diagnostics` measures this on
a set of trajectories (held-out ones, when you have them) and on the top-return ones:

* **plan information gain** (nats per valid step): the action log-likelihood under the
  trajectory's own posterior ``z`` minus that under a prior sample ``z = U(z0)``,
  ``z0 ~ N(0, I)``, and minus that under *another* trajectory's posterior (``_other``).
  Zero means the generator ignores ``z``; positive means the plan explains the actions.
  Differences of log-likelihoods are free of the Gaussian's normalising constants.
  ``info_gain_future`` infers ``z`` from the first half of each trajectory only and scores
  the second half: a posterior cannot have memorised the actions it is scored on there.
* **identifiability**: two independent posterior chains per trajectory; the mean
  distance ``||z0_a - z0_b||`` of chains of the *same* trajectory against that of chains
  of *different* trajectories (``chain_distance_ratio`` = same / cross; 1 = the posterior
  does not depend on the trajectory).
* **energy** ``-log p(z0 | tau, y)`` at the noise start and after the Langevin chain.
* **planning**: ``z ~ p(z0 | y)^w`` for the target ``y``; its predicted return
  ``r(U(z))`` against the target and against the top trajectories' posteriors, ``||z0||``
  of plans against posteriors (a plan far outside the posteriors' norm is off the
  manifold the generator was trained on), and ``plan_gain_top``: the top trajectories'
  action log-likelihood under planned ``z`` minus that under prior ``z`` (nats/step; the
  mean over 8 prior draws).
  Positive means planning for ``y`` moves the policy towards the high-return behaviour.
  ``plan_gain_top_matched`` is the same with each top trajectory's plan inferred for *its own*
  return instead of ``y``: it separates "planning does not reach the behaviour of a return" from
  "the target ``y`` is not the top trajectories' return" (``y`` is often the data's single best).
  ``posterior_gain_top_other`` scores each top trajectory under *another* top trajectory's posterior:
  what a plan that knows the return but not the trajectory (its start, its route) can hope for. Where
  the best trajectories differ in what the return does not tell (a maze with random starts), it is
  well below ``posterior_gain_top``, and that gap is not planning's to close.

Run it from Python (``plan_diagnostics(loss, trajectories, target_return=y)``) or on a
finished run: ``python -m torchrl_lpt.diagnostics RUN_DIR/seed0/checkpoint.pt [--heldout ID]``.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass
from typing import Sequence

import torch
from tensordict import TensorDictBase

from .langevin import crop_batch, infer_plan, posterior_chains
from .planning import PlanStart, check_target, draw_starts

__all__ = ["PlanDiagnostics", "plan_diagnostics", "diagnose_dataset", "diagnose_run", "posterior_chains",
           "action_log_prob_per_step", "crop_batch", "unstable_guidance", "explain", "plan_use_sentence", "main"]


@dataclass
class PlanDiagnostics:
    """Result of :func:`plan_diagnostics` (nats per valid step where it says so)."""

    n_traj: int
    info_gain: float  # own posterior vs prior z, nats/step
    info_gain_other: float  # own posterior vs another trajectory's posterior, nats/step
    chain_distance_same: float
    chain_distance_cross: float
    chain_distance_ratio: float  # same / cross
    energy_start: float  # -log p(z0 | tau, y) at the noise start
    energy_end: float  # ... after the chain
    target_return: float
    plan_return_pred: float  # r(U(z_plan)), data units
    top_return_mean: float  # the top trajectories' mean return
    top_posterior_return_pred: float  # r(U(z)) of their posteriors
    plan_z0_norm: float
    posterior_z0_norm: float
    plan_gain_top: float  # top trajectories: planned z vs prior z, nats/step
    posterior_gain_top: float  # top trajectories: own posterior vs prior z, nats/step
    info_gain_sq_error: float  # info_gain as the drop in squared action error per step (continuous; NaN if discrete)
    info_gain_future: float  # z inferred from the first half of each trajectory, scored on its second half, nats/step
    plan_gain_top_matched: float = float("nan")  # top trajectories: z planned for their own returns vs prior z
    posterior_gain_top_other: float = float("nan")  # top trajectories: another top trajectory's posterior vs prior z

    def to_dict(self) -> dict:
        return asdict(self)

    def format(self) -> str:
        d = self
        return (f"plan information gain {d.info_gain:+.4f} nats/step vs prior z (squared action error "
                f"{-d.info_gain_sq_error:+.4f}; first-half plan on the second half {d.info_gain_future:+.4f}; "
                f"{d.info_gain_other:+.4f} nats vs "
                f"another trajectory's z), n={d.n_traj}; chains same/cross trajectory "
                f"{d.chain_distance_same:.2f}/{d.chain_distance_cross:.2f} (ratio {d.chain_distance_ratio:.3f}); "
                f"energy {d.energy_start:.1f} -> {d.energy_end:.1f}; plan for y={d.target_return:g}: "
                f"r(U(z))={d.plan_return_pred:.3g} (top trajectories: return {d.top_return_mean:.3g}, their "
                f"posteriors predict {d.top_posterior_return_pred:.3g}), ||z0|| plan {d.plan_z0_norm:.2f} vs "
                f"posterior {d.posterior_z0_norm:.2f}; top trajectories' gain: planned z {d.plan_gain_top:+.4f}, "
                f"planned for their own returns {d.plan_gain_top_matched:+.4f}, another top trajectory's posterior "
                f"{d.posterior_gain_top_other:+.4f}, own posterior {d.posterior_gain_top:+.4f} nats/step")


def unstable_guidance(plain: PlanDiagnostics, guided: PlanDiagnostics, return_std: float) -> str | None:
    """A warning when the plans of the larger guidance weight predict a return farther from ``y`` than those of
    the smaller one (by more than ``return_std``, the training returns' spread), else None.

    Raising ``w`` multiplies the return term's pull towards ``y``; a sampler that follows it brings
    ``r(U(z))`` closer. Farther means the chain overshot: with a return head that is sharp in ``z`` (e.g.
    the experimental ``return_scale="std"``) a step of the official size jumps past the target into the flat
    region where the head predicts the data's common return, and stays there (maze2d-medium, w = 3: plans
    for y = 52 predicted 2.2 after 20 steps of 0.045, 51.5 after 200 steps of 0.0045; docs/model.md). A
    smaller ``plan_step_size`` with more ``plan_langevin_steps`` fixes it.
    """
    if not return_std >= 0:
        raise ValueError(f"return_std must be >= 0, got {return_std}")
    y = plain.target_return
    if guided.target_return != y:
        raise ValueError(f"the two diagnostics planned for different targets: {y} and {guided.target_return}")
    off_plain, off_guided = abs(plain.plan_return_pred - y), abs(guided.plan_return_pred - y)
    if off_guided <= off_plain + return_std:
        return None
    return (f"the model predicts a return of {guided.plan_return_pred:.4g} for the plans of the larger guidance "
            f"weight, aimed at y = {y:g}: farther from y than the smaller weight's plans ({plain.plan_return_pred:.4g}; "
            f"plan norms {guided.plan_z0_norm:.2f} against {plain.plan_z0_norm:.2f}), so its planning chain "
            f"overshoots. Plan with a smaller step and more steps, e.g. plan_step_size=<a tenth> "
            f"plan_langevin_steps=<10x> (docs/model.md)")


def action_log_prob_per_step(loss, batch: TensorDictBase, z: torch.Tensor,
                             steps: torch.Tensor | None = None) -> torch.Tensor:
    """``sum_t log p_beta(a_t | ..., z) / n_t`` over the valid steps (or ``steps`` ``[B, T]`` bool), ``[B]``.

    Constants of the likelihood are dropped, so only differences are meaningful.
    """
    mask = batch.get(loss.tensor_keys.mask).bool() if steps is None else steps
    with torch.no_grad():
        lp = loss.action_log_prob_steps(batch, z, mask)  # [B, T], through the modules' keys
    return lp.sum(-1) / mask.sum(-1).clamp_min(1)


def _z(loss, z0: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return loss.latent(z0)


def plan_diagnostics(loss, trajectories: TensorDictBase, *, target_return: float,
                     guidance_weight: float | Sequence[float] = 1.0,
                     top: TensorDictBase | None = None, n_chains: int = 2, posterior_steps: int = 30,
                     plan_steps: int = 20, plan_step_size: float | None = None, plan_start: PlanStart | None = None,
                     prior_draws: int = 8, seed: int = 0, progress: bool = False) -> PlanDiagnostics:
    """Measure whether a trained LPT's plan carries information (see the module docstring).

    Args:
        loss: a trained :class:`~torchrl_lpt.LPTLoss` (it owns the three modules).
        trajectories: ``[B]`` rows of a :class:`~torchrl_lpt.data.TrajectoryDataset`'s ``data``
            (held-out trajectories, ideally), ``B >= 2``.

    Keyword Args:
        target_return: the planning target ``y`` (data units). guidance_weight: ``w``, or a sequence of
            weights: then a list of :class:`PlanDiagnostics`, one per weight, whose posterior figures
            (everything but ``plan_*``) are computed once and shared.
        top: ``[B_top]`` top-return trajectories (default: the top quarter of ``trajectories``).
        n_chains, posterior_steps: posterior chains per trajectory and their length (from noise).
        plan_steps, plan_step_size: the planning sampler.
        plan_start: where the plans start, a :class:`~torchrl_lpt.planning.PlanStart` (default noise), drawn as
            the actor draws (:func:`~torchrl_lpt.planning.draw_starts`); with a ``start_k``, each top
            trajectory's plan is drawn near that trajectory's own first observation, as the actor's for an episode.
        prior_draws: prior plans per top trajectory; the ``*_gain_top*`` figures are against their mean
            log-likelihood.
        seed: seeds every random draw, so two calls on the same model agree.
        progress: a tqdm bar over the stages (posteriors, first-half posteriors, top trajectories, plans, scores):
            on a CPU the whole takes a minute or more.
    """
    several = not isinstance(guidance_weight, (int, float))
    weights = [float(w) for w in guidance_weight] if several else [float(guidance_weight)]
    if not weights:
        raise ValueError("guidance_weight: give a weight or a non-empty sequence of weights")
    B = trajectories.batch_size[0] if trajectories.batch_dims else 0
    if B < 2:
        raise ValueError(f"plan_diagnostics needs at least 2 trajectories, got {B}")
    if prior_draws < 1:
        raise ValueError(f"prior_draws must be >= 1, got {prior_draws}")
    if n_chains < 2:
        raise ValueError(f"n_chains must be >= 2 (identifiability compares two chains per trajectory), got {n_chains}")
    check_target(target_return, "plan_diagnostics: target_return")
    gen = loss.action_likelihood
    start = PlanStart("noise") if plan_start is None else plan_start.fits(loss.latent_shape, gen.obs_dim)
    g = torch.Generator().manual_seed(seed)
    k = loss.tensor_keys
    step_keys = (k.observation, k.action, k.action_mask, k.mask)
    batch = crop_batch(trajectories.exclude(k.chain, k.chain_valid), k.mask, step_keys)
    y = batch.get(loss.tensor_keys.return_).float().reshape(B)
    if top is None:
        top = batch[torch.argsort(y, descending=True)[: max(2, B // 4)]]
    else:
        top = crop_batch(top.exclude(k.chain, k.chain_valid), k.mask, step_keys)
    from tqdm.auto import tqdm

    bar = tqdm(total=4 + n_chains, desc="plan diagnostics: posteriors", disable=not progress, leave=False)

    def stage(name):
        bar.update()
        bar.set_description(f"plan diagnostics: {name}")

    # the longest stage: the bar moves after each of its chains (no step of a run silent for long)
    z0_post, e_start, e_end = posterior_chains(loss, batch, n_chains=n_chains, n_steps=posterior_steps, generator=g,
                                               on_chain=bar.update)
    z_post = _z(loss, z0_post[0])
    z_prior = _z(loss, torch.randn(z0_post[0].shape, generator=g))
    lp_own = action_log_prob_per_step(loss, batch, z_post)
    lp_prior = action_log_prob_per_step(loss, batch, z_prior)
    lp_other = action_log_prob_per_step(loss, batch, z_post.roll(1, 0))
    # the posterior was inferred from the very actions it is scored on; a plan inferred from the first
    # half of a trajectory and scored on the second half cannot have memorised those actions
    mask = batch.get(loss.tensor_keys.mask).bool()
    t = torch.arange(mask.shape[1])
    first = mask & (t < (mask.sum(-1, keepdim=True) // 2).clamp_min(1))  # >= 1 step: no empty mask row
    first_half = batch.clone(False).set(loss.tensor_keys.mask, first)
    bar.set_description("plan diagnostics: first-half posteriors")
    z0_first, _, _ = posterior_chains(loss, first_half, n_chains=1, n_steps=posterior_steps, generator=g)
    second = mask & ~first
    gain_future = (action_log_prob_per_step(loss, batch, _z(loss, z0_first[0]), second)
                   - action_log_prob_per_step(loss, batch, z_prior, second))
    flat = z0_post.flatten(2)  # [n_chains, B, d]
    same = (flat[0] - flat[1]).norm(dim=-1).mean()
    cross = (flat[0] - flat[1].roll(1, 0)).norm(dim=-1).mean()

    n_top = top.batch_size[0]
    stage("top trajectories' posteriors")
    z0_top, _, _ = posterior_chains(loss, top, n_chains=1, n_steps=posterior_steps, generator=g)
    z_top = _z(loss, z0_top[0])
    # planning for each weight (the posterior figures are shared), then what the plans do to the top
    # trajectories' likelihood against a prior plan
    y_top = top.get(k.return_).float().reshape(n_top)
    first_top = top.get(k.observation)[:, 0].reshape(n_top, -1)  # each top trajectory's start

    def plan(targets, w):
        z0_init = draw_starts(start, targets, observation=first_top, normalize=gen.normalize_observation, generator=g)
        with torch.enable_grad():
            return infer_plan(loss.prior, loss.return_head, targets, loss.latent_shape, return_pred_key=k.return_pred,
                              guidance_weight=w, n_steps=plan_steps, step_size=plan_step_size or loss.langevin_step_size,
                              z0_init=z0_init, generator=g)

    stage("plans")
    plans = [plan(torch.full((n_top,), float(target_return)), w) for w in weights]
    matched = [plan(y_top, w) for w in weights]
    # the top trajectories' baseline: the mean over prior_draws prior plans (one draw made the gains
    # noisy by +-0.03 nats/step on 32 maze trajectories), from draws of its own, so that it does not
    # depend on how many plans were drawn before it
    stage("scores")
    g_prior = torch.Generator().manual_seed(seed + 1)
    lp_top_prior = torch.stack([
        action_log_prob_per_step(loss, top, _z(loss, torch.randn((n_top, *loss.latent_shape), generator=g_prior)))
        for _ in range(prior_draws)]).mean(0)
    with torch.no_grad():
        top_pred = loss.predict_return(z_top).mean()
    shared = dict(
        n_traj=B,
        info_gain=float((lp_own - lp_prior).mean()),
        info_gain_other=float((lp_own - lp_other).mean()),
        chain_distance_same=float(same), chain_distance_cross=float(cross),
        chain_distance_ratio=float(same / cross),
        energy_start=float(e_start.mean()), energy_end=float(e_end.mean()),
        target_return=float(target_return),
        top_return_mean=float(top.get(loss.tensor_keys.return_).float().mean()),
        top_posterior_return_pred=float(top_pred),
        posterior_z0_norm=float(flat[0].norm(dim=-1).mean()),
        posterior_gain_top=float((action_log_prob_per_step(loss, top, z_top) - lp_top_prior).mean()),
        posterior_gain_top_other=float((action_log_prob_per_step(loss, top, z_top.roll(1, 0)) - lp_top_prior).mean()),
        # nats depend on the likelihood's sigma_a; ||a - mu||^2 does not: compare models with this
        info_gain_future=float(gain_future.mean()),
        info_gain_sq_error=float("nan") if gen.discrete else float((lp_own - lp_prior).mean()) * 2 * gen.action_std**2,
    )
    out = []
    for z0_plan, z0_matched in zip(plans, matched):
        z_plan = _z(loss, z0_plan)
        with torch.no_grad():
            plan_pred = loss.predict_return(z_plan).mean()
        out.append(PlanDiagnostics(
            **shared,
            plan_return_pred=float(plan_pred),
            plan_z0_norm=float(z0_plan.flatten(1).norm(dim=-1).mean()),
            plan_gain_top=float((action_log_prob_per_step(loss, top, z_plan) - lp_top_prior).mean()),
            plan_gain_top_matched=float((action_log_prob_per_step(loss, top, _z(loss, z0_matched))
                                         - lp_top_prior).mean()),
        ))
    bar.update()
    bar.close()
    return out if several else out[0]


def diagnose_dataset(loss, dataset, *, target_return: float, heldout=None, n_traj: int = 128, n_top: int = 32,
                     guidance_weight: float | Sequence[float] = 1.0, plan_start: PlanStart | None = None,
                     plan_steps: int = 20, plan_step_size: float | None = None, seed: int = 0,
                     progress: bool = False) -> PlanDiagnostics:
    """:func:`plan_diagnostics` on ``n_traj`` random trajectories of ``heldout`` (or of ``dataset``, the
    training data, when there is no held-out set) and on its ``n_top`` best ones."""
    source = dataset if heldout is None else heldout
    g = torch.Generator().manual_seed(seed)
    rows = torch.randperm(len(source), generator=g)[: min(n_traj, len(source))]
    top = torch.argsort(source.returns, descending=True)[: min(n_top, len(source))]
    return plan_diagnostics(loss, source.data[rows], top=source.data[top], target_return=target_return,
                            guidance_weight=guidance_weight, plan_start=plan_start, plan_steps=plan_steps,
                            plan_step_size=plan_step_size, seed=seed, progress=progress)


def diagnose_run(loss, cfg, dataset, *, target_return: float, plan_start: PlanStart, heldout=None, seed: int = 0,
                 guidance_weights: Sequence[float] | None = None, n_traj: int = 128, n_top: int = 32,
                 plan_steps: int | None = None, plan_step_size: float | None = None,
                 progress: bool = False) -> list[PlanDiagnostics]:
    """The plan diagnostics of a training run, as ``examples/lpt_d4rl.py`` reports them and
    ``python -m torchrl_lpt.diagnostics`` recomputes them from the checkpoint: one
    :class:`PlanDiagnostics` per guidance weight (default ``cfg.guidance_weight`` and
    ``cfg.guidance_weight_ei``: LPT and LPT-EI), on ``heldout`` when there is one, with the
    run's planning sampler, ``plan_start`` (:meth:`PlanStart.from_config <torchrl_lpt.planning.PlanStart.from_config>`)
    and the run's seed.
    The same arguments give the same figures (every draw is seeded)."""
    weights = (cfg.guidance_weight, cfg.guidance_weight_ei) if guidance_weights is None else guidance_weights
    return diagnose_dataset(loss, dataset, heldout=heldout, target_return=target_return, n_traj=n_traj, n_top=n_top,
                            guidance_weight=tuple(weights), plan_start=plan_start,
                            plan_steps=cfg.plan_langevin_steps if plan_steps is None else plan_steps,
                            plan_step_size=plan_step_size or cfg.plan_step_size, seed=seed, progress=progress)


# Below this many nats per step of plan information gain the generator is said to ignore its plan: an
# ignored plan measured +0.0003 on maze2d-umaze, a used one +0.07 to +0.27 (docs/results.md).
PLAN_USED_NATS = 0.01

# Each figure of PlanDiagnostics in plain words, for --verbose and the CLI (docs/model.md says more).
EXPLAINED = {
    "info_gain": "how much better a trajectory's own plan z explains its actions than a random plan "
                 "(nats per step; 0: the generator ignores z)",
    "info_gain_future": "the same for a plan inferred from the first half of a trajectory and scored on its "
                        "second half (the plan cannot have memorised those actions)",
    "info_gain_other": "own plan against another trajectory's plan (nats per step)",
    "info_gain_sq_error": "info_gain as the drop in squared action error per step (free of the likelihood's "
                          "action_std)",
    "chain_distance_same": "mean distance ||z0_a - z0_b|| between two posterior chains of the same trajectory",
    "chain_distance_cross": "the same between chains of different trajectories",
    "chain_distance_ratio": "two posterior chains of one trajectory end this close, relative to chains of "
                            "different trajectories (1: the plan does not depend on the trajectory)",
    "energy_start": "-log p(z0 | trajectory, return) at the chains' noise start",
    "energy_end": "the same after the Langevin chain (below energy_start: the chain found likelier plans)",
    "target_return": "the return y the plans are made for",
    "plan_return_pred": "the return the model predicts for its plan, r(U(z)); near y when planning reaches it",
    "top_return_mean": "the mean return of the best trajectories of the set",
    "top_posterior_return_pred": "the return predicted for those trajectories' own plans",
    "plan_z0_norm": "||z0|| of the plans; far above posterior_z0_norm means off the plans the generator was "
                    "trained on",
    "posterior_z0_norm": "||z0|| of the trajectories' own plans",
    "plan_gain_top": "how much better the plan for y explains the best trajectories' actions than a random plan "
                     "(nats per step; > 0: planning for y moves the policy towards them)",
    "plan_gain_top_matched": "the same with each best trajectory's plan made for its own return",
    "posterior_gain_top_other": "another best trajectory's own plan on them: what a plan that knows only the "
                                "return can hope for",
    "posterior_gain_top": "their own plans: the ceiling",
}


def explain(d: PlanDiagnostics) -> str:
    """Every figure of ``d`` on its own line with what it means (``--verbose``; docs/model.md)."""
    lines = [f"  {name} = {getattr(d, name):{'+' if 'gain' in name else ''}.4g}: {text}"
             for name, text in EXPLAINED.items()]
    return "\n".join(lines + [f"  (n = {d.n_traj} trajectories; docs/model.md, \"Does the plan carry information?\")"])


def plan_use_sentence(d: PlanDiagnostics) -> str:
    """One plain sentence: does the generator use its plan, and does planning for y reach the best behaviour?"""
    used = d.info_gain >= PLAN_USED_NATS
    head = (f"The plan is used: a trajectory's own plan explains its actions better than a random plan "
            f"(+{d.info_gain:.2f} nats per step)" if used else
            f"The plan is ignored: a trajectory's own plan explains its actions no better than a random plan "
            f"({d.info_gain:+.3f} nats per step, below {PLAN_USED_NATS}), so LPT acts like behaviour cloning")
    if not used:
        return head + "."
    reach = "moves the policy towards" if d.plan_gain_top >= PLAN_USED_NATS else "does not move the policy towards"
    sentence = (f"{head}; planning for y = {d.target_return:g} {reach} the set's best trajectories (mean return "
                f"{d.top_return_mean:.4g}; {d.plan_gain_top:+.2f} nats per step).")
    if d.top_return_mean < d.target_return and not math.isnan(d.plan_gain_top_matched):
        # y is not their return (often the data's single best, or the set holds no good trajectory): whether
        # planning reaches a return's behaviour is then the matched figure's question
        own = "better" if d.plan_gain_top_matched >= PLAN_USED_NATS else "no better"
        sentence += (f" They return less than y: planned for their own returns, the plans explain them {own} than "
                     f"a random plan ({d.plan_gain_top_matched:+.2f} nats per step).")
    return sentence


def main(argv=None) -> int:
    """``python -m torchrl_lpt.diagnostics CHECKPOINT [--dataset ID] [--heldout ID] [--root DIR] ...``: the figures
    ``examples/lpt_d4rl.py`` reported for the run (same split, weights, sampler and seed), or variations."""
    from .config import PLANNING_FIELDS, apply_planning_overrides

    p = argparse.ArgumentParser(prog="python -m torchrl_lpt.diagnostics",
                                description="Does a trained LPT use its plan z? The plan diagnostics of a run, as "
                                            "examples/lpt_d4rl.py reports them (docs/model.md).")
    p.add_argument("checkpoint", help="a checkpoint.pt written by training (examples/lpt_d4rl.py: RUN/seed*/checkpoint.pt)")
    p.add_argument("--dataset", default=None, help="Minari id of the training data (default: the checkpoint's source)")
    p.add_argument("--heldout", default=None, help="Minari id of held-out trajectories (default: the trajectories "
                   "the run held out of --dataset, else the training data)")
    p.add_argument("--root", default=None, help="Minari root of --dataset (default $MINARI_DATASETS_PATH or ~/.minari/datasets)")
    p.add_argument("--heldout-root", default=None, help="Minari root of --heldout (default: --root)")
    p.add_argument("--target-return", default=None, help="planning target y: a number, 'data_max', 'ref_max', 'env_target'")
    p.add_argument("--guidance-weight", type=float, default=None,
                   help="plan with this w alone (default: the checkpoint's guidance_weight, reported, and "
                        "guidance_weight_ei, as the run did)")
    p.add_argument("--seed", type=int, default=None, help="seed of the diagnostics' draws (default: the run's)")
    p.add_argument("--n-traj", type=int, default=128, help="trajectories to diagnose (default 128, as the run)")
    p.add_argument("--json", action="store_true", help="print the figures as JSON (those of the first weight)")
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="how the plans are made, as examples/lpt_d4rl.py takes it (default: the checkpoint's config): "
                        f"{', '.join(PLANNING_FIELDS)}; e.g. plan_init=chain plan_langevin_steps=0 scores the best "
                        "training trajectory's own chain")
    args = p.parse_intermixed_args(argv)  # key=value before or after the flags
    if args.n_traj < 2:
        p.error(f"--n-traj must be >= 2, got {args.n_traj}")
    from .checkpoint import load_checkpoint
    from .data import TrajectoryDataset
    from .factory import training_split
    from .planning import resolve_target

    torch.set_num_threads(1)
    try:
        loss, cfg, state = load_checkpoint(args.checkpoint)
        cfg = apply_planning_overrides(cfg, args.overrides)  # before any data is read
        dataset_id = args.dataset or state["spec"].get("source")
        print(f"reading {dataset_id} ...", file=sys.stderr, flush=True)
        dataset = TrajectoryDataset.from_minari(dataset_id, root=args.root)
        heldout = None if args.heldout is None else TrajectoryDataset.from_minari(
            args.heldout, root=args.heldout_root or args.root)
        dataset, split_heldout = training_split(dataset, int(state["spec"]["n_traj"]), repr(dataset_id))
        if heldout is not None:
            where = f"held-out trajectories of {args.heldout}"
        elif split_heldout is not None:
            heldout, where = split_heldout, (f"held-out trajectories ({len(split_heldout)} of {dataset_id} that the "
                                             "run left out of training)")
        else:
            where = f"training trajectories of {dataset_id} (the run held none out)"
        target = resolve_target(args.target_return, cfg, {"return_max": float(dataset.returns.max())},
                                dataset.ref_scores)
        seed = int(state.get("extra", {}).get("seed", 0)) if args.seed is None else args.seed
        start = PlanStart.from_config(cfg, state["chains"], dataset.returns, loss=loss.eval(), dataset=dataset,
                                      targets=[target])
        print(f"plan diagnostics on {where} (a minute or two on a CPU) ...", file=sys.stderr, flush=True)
        d = diagnose_run(loss, cfg, dataset, target_return=target, plan_start=start, heldout=heldout, seed=seed,
                         guidance_weights=None if args.guidance_weight is None else (args.guidance_weight,),
                         n_traj=args.n_traj, progress=True)[0]
    except (FileNotFoundError, KeyError, ValueError) as err:
        print(f"error: {err.args[0] if err.args else err}", file=sys.stderr)
        return 2
    w = cfg.guidance_weight if args.guidance_weight is None else args.guidance_weight
    print(json.dumps(d.to_dict(), indent=2) if args.json else
          f"{args.checkpoint}, plan diagnostics on {where}, plans for y={target:g} with w={w:g}:\n"
          f"{plan_use_sentence(d)}\n{explain(d)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
