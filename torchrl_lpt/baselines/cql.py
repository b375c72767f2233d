"""Conservative Q-Learning on the trajectories' transitions, with TorchRL's ``CQLLoss``.

Kumar et al., "Conservative Q-Learning for Offline Reinforcement Learning"
(NeurIPS 2020), CQL(H) with a SAC actor: a ``TanhNormal`` actor, twin Q networks
with Polyak-averaged targets, the conservative term ``min_q_weight *
(logsumexp_a Q(s, a) - Q(s, a_data))`` over ``num_random`` uniform, current-policy
and next-policy actions, and an automatically tuned entropy temperature.
Everything but the networks and the loop is TorchRL's :class:`~torchrl.objectives.CQLLoss`.

The transitions come from :meth:`~torchrl_lpt.data.TrajectoryDataset.transitions`:
the dataset's own step rewards (so after ``delayed_rewards()`` CQL sees one
reward per trajectory, at its end), terminations from the data (a time-limit
truncation still bootstraps). Continuous actions in ``[-1, 1]`` only (where CQL
draws its random actions). Acting is greedy: ``tanh`` of the actor's mean.

Examples:
    >>> from torchrl_lpt.baselines.cql import CQLConfig, train_cql  # doctest: +SKIP
    >>> res = train_cql(ds, CQLConfig(), seed=0)  # doctest: +SKIP
    >>> evaluate(res.policy(), env_factory, ref_scores=ds.ref_scores)  # doctest: +SKIP
"""
from __future__ import annotations

import time
from dataclasses import dataclass

from ._common import config_from
from ._offline import OfflineRLResult, fit, make_actor, make_qvalue, offline_transitions

__all__ = ["CQLConfig", "cql_config", "train_cql"]


@dataclass
class CQLConfig:
    """CQL settings: the CQL paper's Gym-MuJoCo choices, on CPU-sized networks and budget.

    The paper: 3 x 256 networks, actor lr 1e-4, critic lr 3e-4, batch 256,
    ``min_q_weight`` (alpha) 5, 10 sampled actions, no Lagrange tuning, 1M steps
    on a GPU. CQL is the costliest baseline per step: each batch evaluates both Q
    networks on ``3 * num_random`` extra actions per state, so time per step grows
    with ``batch_size * hidden**2``. Defaults here: 2 x 128 networks, batch 128,
    20k steps (Hopper-sized data: about 0.1 s per step on one shared CPU core,
    some 30 min; docs/baselines.md has the measurements). The paper's sizes are
    ``hidden=256 n_layers=3 batch_size=256 train_steps=1000000``, a GPU budget.
    CQL's locomotion scores are still rising at 20k steps: state the budget next
    to any number. ``deterministic_backup=True`` drops the entropy from the TD
    target (as CORL's and the paper's offline runs do).

    reward_scale, reward_bias: ``r' = reward_scale * r + reward_bias`` in the TD target.
    bc_steps: the first steps train the actor by likelihood of the data's action
        (the paper's ``policy_eval_start``) instead of by Q.
    lagrange_thresh: the target of the conservative gap when ``with_lagrange``.
    """

    hidden: int = 128
    n_layers: int = 2
    actor_lr: float = 1e-4
    critic_lr: float = 3e-4
    alpha_lr: float = 1e-4
    batch_size: int = 128
    train_steps: int = 20_000
    gamma: float = 0.99
    tau: float = 0.005
    min_q_weight: float = 5.0
    temperature: float = 1.0
    num_random: int = 10
    with_lagrange: bool = False
    lagrange_thresh: float = 10.0
    deterministic_backup: bool = True
    max_q_backup: bool = False
    bc_steps: int = 0
    reward_scale: float = 1.0
    reward_bias: float = 0.0
    loss_function: str = "l2"

    def __post_init__(self):
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"CQLConfig.gamma must be in [0, 1], got {self.gamma}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"CQLConfig.tau must be in (0, 1], got {self.tau}")
        if self.num_random < 1 or self.batch_size < 1:
            raise ValueError(f"CQLConfig.num_random and batch_size must be >= 1, got {self.num_random}, "
                             f"{self.batch_size}")


def cql_config(base: dict | None = None, overrides=()) -> CQLConfig:
    """A :class:`CQLConfig` from ``base`` fields and ``["key=value", ...]`` overrides."""
    return config_from(CQLConfig, base, overrides)


def train_cql(dataset, cfg: CQLConfig | None = None, *, steps: int | None = None, seed: int = 0, logger=None,
              log_every: int = 100, progress: bool = True, callback=None) -> OfflineRLResult:
    """Train CQL on a :class:`~torchrl_lpt.data.TrajectoryDataset`'s transitions.

    One Adam step per batch on ``loss_actor`` (``loss_actor_bc`` for the first
    ``bc_steps``) + ``loss_qvalue`` + ``loss_cql`` + ``loss_alpha`` (+
    ``loss_alpha_prime``), with per-network learning rates, then a Polyak update
    of the target Q networks.

    ``callback(steps_done, result)``: as :func:`~torchrl_lpt.baselines.dt.train_dt`'s (after every
    step, with the result whose policy acts with the current weights; True stops training).

    Returns:
        an :class:`~torchrl_lpt.baselines._offline.OfflineRLResult`; ``.policy()`` acts greedily.
    """
    import torch
    from torchrl.objectives import CQLLoss

    cfg = cfg or CQLConfig()
    transitions = offline_transitions(dataset, "CQL", reward_scale=cfg.reward_scale, reward_bias=cfg.reward_bias)
    torch.manual_seed(seed)
    actor = make_actor(dataset, cfg.hidden, cfg.n_layers)
    loss_module = CQLLoss(actor, make_qvalue(dataset, cfg.hidden, cfg.n_layers), loss_function=cfg.loss_function,
                          temperature=cfg.temperature, min_q_weight=cfg.min_q_weight, max_q_backup=cfg.max_q_backup,
                          deterministic_backup=cfg.deterministic_backup, num_random=cfg.num_random,
                          with_lagrange=cfg.with_lagrange, lagrange_thresh=cfg.lagrange_thresh)
    loss_module.make_value_estimator(gamma=cfg.gamma)
    groups = [{"params": list(loss_module.actor_network_params.values(True, True)), "lr": cfg.actor_lr},
              {"params": list(loss_module.qvalue_network_params.values(True, True)), "lr": cfg.critic_lr},
              {"params": [loss_module.log_alpha], "lr": cfg.alpha_lr}]
    if cfg.with_lagrange:
        groups.append({"params": [loss_module.log_alpha_prime], "lr": cfg.critic_lr})

    def total_loss(out, step):
        actor_term = out["loss_actor_bc"] if step < cfg.bc_steps else out["loss_actor"]
        loss = actor_term + out["loss_qvalue"] + out["loss_cql"] + out["loss_alpha"]
        return loss + out["loss_alpha_prime"] if cfg.with_lagrange else loss

    result = OfflineRLResult(name="cql", actor=actor, loss_module=loss_module, cfg=cfg, obs_dim=dataset.obs_dim,
                             action_dim=dataset.action_dim, history=[], wall_time=0.0)
    t0 = time.perf_counter()
    result.history = fit("CQL", loss_module, groups, transitions, cfg, total_loss=total_loss, steps=steps,
                         seed=seed, logger=logger, log_every=log_every, progress=progress,
                         callback=None if callback is None else lambda done: callback(done, result))
    result.wall_time = time.perf_counter() - t0
    return result
