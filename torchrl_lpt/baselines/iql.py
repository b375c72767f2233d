"""Implicit Q-Learning on the trajectories' transitions, with TorchRL's ``IQLLoss``.

Kostrikov et al., "Offline Reinforcement Learning with Implicit Q-Learning"
(ICLR 2022): ``V`` fitted to an upper expectile (``expectile``, tau) of the twin
target ``Q`` over the data's actions only, ``Q`` to ``r + gamma V(s')``, and the
actor by advantage-weighted regression ``exp(beta (Q - V)) log pi(a_data | s)``
(``temperature``, beta). It never queries ``Q`` off the data's actions, so it is
much cheaper than CQL per step. Same transitions,
actor, networks and loop as :mod:`~torchrl_lpt.baselines.cql`.

Examples:
    >>> from torchrl_lpt.baselines.iql import IQLConfig, train_iql  # doctest: +SKIP
    >>> res = train_iql(ds, IQLConfig(), seed=0)  # doctest: +SKIP
    >>> evaluate(res.policy(), env_factory, ref_scores=ds.ref_scores)  # doctest: +SKIP
"""
from __future__ import annotations

import time
from dataclasses import dataclass

from ._common import config_from
from ._offline import OfflineRLResult, fit, make_actor, make_qvalue, make_value, offline_transitions

__all__ = ["IQLConfig", "iql_config", "iql_reward_scale", "train_iql"]


@dataclass
class IQLConfig:
    """IQL settings; defaults: the IQL paper's Gym-MuJoCo ones (2 x 256, lr 3e-4, batch 256, tau 0.7, beta 3).

    The paper trains 1M steps (and decays the actor's learning rate by a cosine
    schedule, left out here); 20k steps by default here (Hopper-sized data: about
    0.06 s per step on one shared CPU core, some 20 min; docs/baselines.md).

    reward_scale: ``r' = reward_scale * r``; None: the paper's locomotion rule,
        ``1000 / (max return - min return)`` of the dataset (:func:`iql_reward_scale`).
    """

    hidden: int = 256
    n_layers: int = 2
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    value_lr: float = 3e-4
    batch_size: int = 256
    train_steps: int = 20_000
    gamma: float = 0.99
    tau: float = 0.005
    expectile: float = 0.7
    temperature: float = 3.0
    reward_scale: float | None = None
    loss_function: str = "l2"

    def __post_init__(self):
        if not 0.0 < self.expectile < 1.0:
            raise ValueError(f"IQLConfig.expectile must be in (0, 1), got {self.expectile}")
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"IQLConfig.gamma must be in [0, 1], got {self.gamma}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"IQLConfig.tau must be in (0, 1], got {self.tau}")


def iql_config(base: dict | None = None, overrides=()) -> IQLConfig:
    """An :class:`IQLConfig` from ``base`` fields and ``["key=value", ...]`` overrides."""
    return config_from(IQLConfig, base, overrides)


def iql_reward_scale(dataset) -> float:
    """``1000 / (max return - min return)``, IQL's reward normalisation for locomotion (1 if all returns are equal).

    The returns are per trajectory, so the scale is the same under delayed rewards.
    """
    spread = float(dataset.returns.max() - dataset.returns.min())
    return 1000.0 / spread if spread > 0 else 1.0


def train_iql(dataset, cfg: IQLConfig | None = None, *, steps: int | None = None, seed: int = 0, logger=None,
              log_every: int = 100, progress: bool = True, callback=None) -> OfflineRLResult:
    """Train IQL on a :class:`~torchrl_lpt.data.TrajectoryDataset`'s transitions.

    One Adam step per batch on ``loss_actor + loss_qvalue + loss_value`` (each term
    reaches only its own network), per-network learning rates, then a Polyak
    update of the target networks.

    ``callback(steps_done, result)``: as :func:`~torchrl_lpt.baselines.dt.train_dt`'s (after every
    step, with the result whose policy acts with the current weights; True stops training).

    Returns:
        an :class:`~torchrl_lpt.baselines._offline.OfflineRLResult`; ``.policy()`` acts greedily.
    """
    import torch
    from torchrl.objectives import IQLLoss

    cfg = cfg or IQLConfig()
    scale = iql_reward_scale(dataset) if cfg.reward_scale is None else cfg.reward_scale
    transitions = offline_transitions(dataset, "IQL", reward_scale=scale)
    torch.manual_seed(seed)
    actor = make_actor(dataset, cfg.hidden, cfg.n_layers)
    loss_module = IQLLoss(actor, make_qvalue(dataset, cfg.hidden, cfg.n_layers),
                          make_value(dataset, cfg.hidden, cfg.n_layers), loss_function=cfg.loss_function,
                          temperature=cfg.temperature, expectile=cfg.expectile)
    loss_module.make_value_estimator(gamma=cfg.gamma)
    groups = [{"params": list(loss_module.actor_network_params.values(True, True)), "lr": cfg.actor_lr},
              {"params": list(loss_module.qvalue_network_params.values(True, True)), "lr": cfg.critic_lr},
              {"params": list(loss_module.value_network_params.values(True, True)), "lr": cfg.value_lr}]

    def total_loss(out, step):
        return out["loss_actor"] + out["loss_qvalue"] + out["loss_value"]

    result = OfflineRLResult(name="iql", actor=actor, loss_module=loss_module, cfg=cfg, obs_dim=dataset.obs_dim,
                             action_dim=dataset.action_dim, history=[], wall_time=0.0)
    t0 = time.perf_counter()
    result.history = fit("IQL", loss_module, groups, transitions, cfg, total_loss=total_loss, steps=steps,
                         seed=seed, logger=logger, log_every=log_every, progress=progress,
                         callback=None if callback is None else lambda done: callback(done, result))
    result.wall_time = time.perf_counter() - t0
    return result
