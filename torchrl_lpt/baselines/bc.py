"""Behaviour cloning, and %BC: an MLP from the current observation to the data's action.

The plainest offline baseline, and the one LPT must beat to show its plan
matters: a policy ``pi(a | s_t)`` fitted to every step of the trajectories LPT
learns from. Continuous actions: ``a = b * tanh(MLP(s))``, mean-squared error to
the data's action (the tanh bound matches DT's ``TanhDelta`` and CQL's
``TanhNormal``). Discrete actions: logits, cross-entropy to the one-hot data
action with illegal actions (``action_mask``) masked out, and the policy plays
the most likely legal action.

``top_fraction`` gives the DT paper's "%BC" (Chen et al. 2021, Sec. 5.1): BC on
the top ``x`` of the *steps*, taking whole trajectories in decreasing order of
return until they hold ``x`` of the dataset's steps. It is the return-filtered
imitation that return-conditioned methods are compared to.

Examples:
    >>> from torchrl_lpt.baselines.bc import BCConfig, train_bc  # doctest: +SKIP
    >>> res = train_bc(ds, BCConfig(top_fraction=0.1), seed=0)  # 10%BC  # doctest: +SKIP
    >>> evaluate(res.policy(), env_factory, ref_scores=ds.ref_scores)  # doctest: +SKIP
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from ..rolling import discrete_action
from ._common import ObsNormalizer, check_steps, config_from, mlp, require_continuous, run_steps

__all__ = ["BCConfig", "bc_config", "BCNet", "BCPolicy", "BCResult", "top_fraction_trajectories", "train_bc"]


@dataclass
class BCConfig:
    """Behaviour-cloning settings.

    Defaults: a 2 x 256 ReLU MLP, Adam 1e-3, batch 256 steps, 10k steps (about a
    minute on one CPU core for locomotion data; BC's loss flattens well before).

    top_fraction: in ``(0, 1]``; 1 is plain BC, 0.1 is "10%BC".
    action_bound: continuous actions are ``b * tanh(.)``.
    """

    hidden: int = 256
    n_layers: int = 2
    lr: float = 1e-3
    weight_decay: float = 0.0
    batch_size: int = 256
    train_steps: int = 10_000
    top_fraction: float = 1.0
    action_bound: float = 1.0

    def __post_init__(self):
        if not 0.0 < self.top_fraction <= 1.0:
            raise ValueError(f"BCConfig.top_fraction must be in (0, 1], got {self.top_fraction}")
        if not self.action_bound > 0:
            raise ValueError(f"BCConfig.action_bound must be > 0, got {self.action_bound}")


def bc_config(base: dict | None = None, overrides=()) -> BCConfig:
    """A :class:`BCConfig` from ``base`` fields and ``["key=value", ...]`` overrides."""
    return config_from(BCConfig, base, overrides)


class BCNet(nn.Module):
    """``observation [..., obs_dim] -> [..., action_dim]``: the bounded action, or the logits when discrete."""

    def __init__(self, obs_dim: int, action_dim: int, cfg: BCConfig, *, obs_loc, obs_scale, discrete: bool):
        super().__init__()
        self.normalize = ObsNormalizer(obs_loc, obs_scale)
        self.body = mlp(obs_dim, action_dim, cfg.hidden, cfg.n_layers)
        self.discrete, self.action_bound = bool(discrete), float(cfg.action_bound)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        out = self.body(self.normalize(observation))
        return out if self.discrete else self.action_bound * torch.tanh(out)


class BCPolicy(TensorDictModuleBase):
    """Acts with a :class:`BCNet`: reads ``observation`` (and ``action_mask`` when discrete), writes ``action``.

    Stateless, so :func:`~torchrl_lpt.eval.evaluate` runs it as it is. Discrete:
    the one-hot of the most likely legal action.
    """

    def __init__(self, net: BCNet, *, action_mask_key: str = "action_mask"):
        super().__init__()
        self.net, self.action_mask_key = net, action_mask_key
        self.in_keys = ["observation"] + ([action_mask_key] if net.discrete else [])
        self.out_keys = ["action"]

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self.net(tensordict.get("observation").float())
        if self.net.discrete:
            out = discrete_action(out, tensordict.get(self.action_mask_key, None), sample=False)
        tensordict.set("action", out)
        return tensordict


@dataclass
class BCResult:
    net: BCNet
    cfg: BCConfig
    obs_dim: int
    action_dim: int
    history: list
    wall_time: float
    n_traj_used: int

    def policy(self) -> BCPolicy:
        return BCPolicy(self.net).eval()

    def state_dict(self) -> dict:
        return {"net": self.net.state_dict(), "config": asdict(self.cfg), "obs_dim": self.obs_dim,
                "action_dim": self.action_dim, "discrete": self.net.discrete, "n_traj_used": self.n_traj_used}


def top_fraction_trajectories(returns: torch.Tensor, lengths: torch.Tensor, fraction: float) -> torch.Tensor:
    """Indices of the highest-return trajectories that together hold ``fraction`` of the steps (%BC).

    Trajectories are taken in decreasing order of return (ties in dataset order)
    until their steps reach ``ceil(fraction * total_steps)``; at least one.

    Args:
        returns, lengths: ``[n_traj]``.
    """
    order = torch.sort(returns, descending=True, stable=True).indices
    need = math.ceil(fraction * int(lengths.sum()))
    steps_before = torch.cumsum(lengths[order], 0) - lengths[order]
    return order[steps_before < need]


def _steps_of(dataset, traj: torch.Tensor) -> dict:
    """The valid steps of trajectories ``traj``: observation / action (/ action_mask) ``[N, *]``."""
    data = dataset.data[traj]
    mask = data["mask"]
    out = {"observation": data["observation"][mask], "action": data["action"][mask]}
    if "action_mask" in data.keys():
        out["action_mask"] = data["action_mask"][mask]
    return out


def bc_loss(net: BCNet, batch: dict) -> torch.Tensor:
    """MSE to the data's action (continuous), or masked cross-entropy to it (discrete); mean over the batch."""
    out = net(batch["observation"])
    if not net.discrete:
        return nn.functional.mse_loss(out, batch["action"])
    if "action_mask" in batch:
        out = out.masked_fill(~batch["action_mask"], float("-inf"))
    return nn.functional.cross_entropy(out, batch["action"].argmax(-1))


def train_bc(dataset, cfg: BCConfig | None = None, *, steps: int | None = None, seed: int = 0, logger=None,
             log_every: int = 100, progress: bool = True, callback=None) -> BCResult:
    """Train BC (or %BC with ``cfg.top_fraction < 1``) on a :class:`~torchrl_lpt.data.TrajectoryDataset`.

    Batches of ``cfg.batch_size`` steps drawn uniformly (with replacement) from the
    valid steps of the kept trajectories; Adam. Returns a :class:`BCResult` whose
    ``policy()`` :func:`~torchrl_lpt.eval.evaluate` runs. ``callback(steps_done, result)``: as
    :func:`~torchrl_lpt.baselines.dt.train_dt`'s.
    """
    cfg = cfg or BCConfig()
    total = check_steps(cfg.train_steps if steps is None else steps)
    discrete = bool(dataset.discrete)
    if not discrete:
        require_continuous(dataset, "BC", cfg.action_bound)
    traj = top_fraction_trajectories(dataset.returns, dataset.lengths, cfg.top_fraction)
    steps_data = _steps_of(dataset, traj)
    n = len(steps_data["action"])
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    net = BCNet(dataset.obs_dim, dataset.action_dim, cfg, obs_loc=dataset.obs_loc, obs_scale=dataset.obs_scale,
                discrete=discrete)
    optimizer = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)

    def step_loss(step):
        idx = torch.randint(0, n, (cfg.batch_size,), generator=gen)
        loss = bc_loss(net, {k: v[idx] for k, v in steps_data.items()})
        return loss, {"train/bc_loss": loss}

    result = BCResult(net=net, cfg=cfg, obs_dim=dataset.obs_dim, action_dim=dataset.action_dim, history=[],
                      wall_time=0.0, n_traj_used=len(traj))
    t0 = time.perf_counter()
    name = "BC" if cfg.top_fraction == 1.0 else f"{cfg.top_fraction:.0%}BC"
    result.history = run_steps(name, total, step_loss, optimizer, net, postfix={"loss": "train/bc_loss"},
                               logger=logger, log_every=log_every, progress=progress,
                               callback=None if callback is None else lambda done: callback(done, result))
    result.wall_time = time.perf_counter() - t0
    return result
