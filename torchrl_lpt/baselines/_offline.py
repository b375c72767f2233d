"""What CQL and IQL share: TanhNormal actor and Q / V networks, the transitions, the training loop, the result.

Both are TD methods on TED transitions (:meth:`~torchrl_lpt.data.TrajectoryDataset.transitions`)
with TorchRL's losses; they differ only in the loss and its terms, so the rest
is written once here.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Callable

import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, TensorDictModule
from torch import nn

from ._common import ObsNormalizer, check_steps, mlp, require_continuous, run_steps

__all__ = ["make_actor", "make_qvalue", "make_value", "offline_transitions", "OfflineRLResult", "fit"]

# TanhNormal's log-density is infinite at +-1: data actions on the bound are pulled inside by this much
_ACTION_EPS = 1e-4


class _Actor(nn.Module):
    """``observation -> (loc, scale)`` of the pre-tanh Gaussian."""

    def __init__(self, obs_dim, action_dim, hidden, n_layers, obs_loc, obs_scale):
        super().__init__()
        from tensordict.nn import NormalParamExtractor

        self.normalize = ObsNormalizer(obs_loc, obs_scale)
        self.body = mlp(obs_dim, 2 * action_dim, hidden, n_layers)
        self.split = NormalParamExtractor()

    def forward(self, observation):
        return self.split(self.body(self.normalize(observation)))


class _Critic(nn.Module):
    """``Q(s, a)`` ``[..., 1]`` from the normalised observation and the action; ``V(s)`` when ``action_dim=0``."""

    def __init__(self, obs_dim, action_dim, hidden, n_layers, obs_loc, obs_scale):
        super().__init__()
        self.normalize = ObsNormalizer(obs_loc, obs_scale)
        self.body = mlp(obs_dim + action_dim, 1, hidden, n_layers)

    def forward(self, observation, action=None):
        x = self.normalize(observation)
        return self.body(x if action is None else torch.cat([x, action], -1))


def make_actor(dataset, hidden: int, n_layers: int):
    """TorchRL ``ProbabilisticActor`` with a ``TanhNormal`` on ``[-1, 1]``; acting is greedy (``tanh(loc)``)."""
    from torchrl.data import Bounded
    from torchrl.modules import ProbabilisticActor, TanhNormal

    net = _Actor(dataset.obs_dim, dataset.action_dim, hidden, n_layers, dataset.obs_loc, dataset.obs_scale)
    module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
    spec = Bounded(-torch.ones(dataset.action_dim), torch.ones(dataset.action_dim), (dataset.action_dim,))
    return ProbabilisticActor(module, in_keys=["loc", "scale"], spec=spec, distribution_class=TanhNormal,
                              default_interaction_type=InteractionType.DETERMINISTIC)


def make_qvalue(dataset, hidden: int, n_layers: int):
    """TorchRL ``ValueOperator`` ``(observation, action) -> state_action_value`` (the loss makes the twin)."""
    from torchrl.modules import ValueOperator

    net = _Critic(dataset.obs_dim, dataset.action_dim, hidden, n_layers, dataset.obs_loc, dataset.obs_scale)
    return ValueOperator(net, in_keys=["observation", "action"])


def make_value(dataset, hidden: int, n_layers: int):
    """TorchRL ``ValueOperator`` ``observation -> state_value`` (IQL's ``V``)."""
    from torchrl.modules import ValueOperator

    net = _Critic(dataset.obs_dim, 0, hidden, n_layers, dataset.obs_loc, dataset.obs_scale)
    return ValueOperator(net, in_keys=["observation"], out_keys=["state_value"])


def offline_transitions(dataset, who: str, *, reward_scale: float, reward_bias: float = 0.0) -> TensorDict:
    """The dataset's TED transitions ``[N]`` for a TD loss, checked, with ``r' = reward_scale * r + reward_bias``.

    Actions on the ``[-1, 1]`` bound are moved inside by 1e-4 (finite TanhNormal log-densities).

    Raises:
        ValueError: discrete actions, actions outside ``[-1, 1]`` (the actor's range, and
            where CQL draws its random actions), no termination flags, or a
            non-finite reward scale.
    """
    require_continuous(dataset, who)
    if not (torch.isfinite(torch.tensor(reward_scale)) and torch.isfinite(torch.tensor(reward_bias))):
        raise ValueError(f"{who}: reward_scale and reward_bias must be finite, got {reward_scale}, {reward_bias}")
    td = dataset.transitions()
    td["action"] = td["action"].clamp(-1 + _ACTION_EPS, 1 - _ACTION_EPS)
    td["next", "reward"] = td["next", "reward"] * reward_scale + reward_bias
    return td


@dataclass
class OfflineRLResult:
    """A trained CQL / IQL agent.

    Attributes:
        actor: the ``ProbabilisticActor`` (reads ``observation``, writes ``action``).
        loss_module: the TorchRL loss holding every network, target network and temperature.
        cfg: the config. history: ``[{"step", "train/...": ...}]``. wall_time: seconds.
    """

    name: str
    actor: nn.Module
    loss_module: nn.Module
    cfg: object
    obs_dim: int
    action_dim: int
    history: list
    wall_time: float

    def policy(self):
        """The greedy policy (``tanh`` of the Gaussian's mean) for :func:`~torchrl_lpt.eval.evaluate`."""
        return self.actor.eval()

    @torch.no_grad()
    def q_values(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Both Q networks' ``Q(s, a)``: ``[2, *batch]`` (scaled reward units) for ``observation [*batch, obs_dim]``,
        ``action [*batch, act_dim]``."""
        td = TensorDict({"observation": observation, "action": action}, batch_size=observation.shape[:-1])
        qnet, params = self.loss_module.qvalue_network, self.loss_module.qvalue_network_params
        out = []
        for i in range(params.shape[0]):
            with params[i].to_module(qnet):
                out.append(qnet(td.clone()).get("state_action_value")[..., 0])
        return torch.stack(out)

    def state_dict(self) -> dict:
        return {"algorithm": self.name, "loss_module": self.loss_module.state_dict(), "config": asdict(self.cfg),
                "obs_dim": self.obs_dim, "action_dim": self.action_dim}


def fit(name: str, loss_module, param_groups: list[dict], transitions: TensorDict, cfg, *,
        total_loss: Callable[[TensorDict, int], torch.Tensor], steps: int | None, seed: int, logger, log_every: int,
        progress: bool, callback: Callable[[int], bool] | None = None) -> list:
    """CQL's and IQL's loop (:func:`~torchrl_lpt.baselines._common.run_steps`): uniform batches of transitions,
    one Adam step on ``total_loss``, then a Polyak update of the target networks.

    ``total_loss(loss_td, step)`` sums the loss module's terms for that step;
    every ``loss_*`` term (and ``alpha``, where present) is logged, averaged over
    ``log_every`` steps; ``callback(steps_done)`` runs after every step and stops the loop by
    returning True. Returns the history.
    """
    from torchrl.objectives import SoftUpdate

    total = check_steps(cfg.train_steps if steps is None else steps)
    gen = torch.Generator().manual_seed(seed)
    optimizer = torch.optim.Adam(param_groups)
    updater = SoftUpdate(loss_module, tau=cfg.tau)
    n = transitions.shape[0]

    def step_loss(step):
        out = loss_module(transitions[torch.randint(0, n, (cfg.batch_size,), generator=gen)])
        terms = {f"train/{k}": v for k, v in out.items() if k.startswith("loss_") or k == "alpha"}
        return total_loss(out, step), terms

    return run_steps(name, total, step_loss, optimizer, loss_module, after_step=updater.step,
                     postfix={"q": "train/loss_qvalue", "actor": "train/loss_actor"}, fmt=".3g", logger=logger,
                     log_every=log_every, progress=progress, callback=callback)
