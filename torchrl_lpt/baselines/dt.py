"""Decision Transformer baseline, return-to-go or final-return conditioned, on TorchRL's DT stack.

Chen et al., "Decision Transformer: Reinforcement Learning via Sequence Modeling"
(NeurIPS 2021). Built from TorchRL's parts: :class:`torchrl.modules.DTActor` (GPT-2
from ``transformers``: install the ``[dt]`` extra), a ``ProbabilisticActor`` with a
``TanhDelta`` head, :class:`torchrl.objectives.DTLoss` (L2 on actions) and
:class:`torchrl.modules.DecisionTransformerInferenceWrapper` (last action of the window).

Discrete actions (e.g. Connect Four): the same ``DTActor`` gives one logit per action
(out key ``logits``), trained with cross-entropy on the one-hot data actions; illegal
actions (``action_mask``, where the data have one) are masked out of the softmax in
training and at acting time, and the policy plays the most likely legal action
(one-hot). TorchRL has no discrete DT loss, so that cross-entropy is ours.

Two conditionings (``DTConfig.conditioning``), the same network and training loop:

* ``"rtg"`` -- the standard DT of Chen et al. (the DT numbers of the LPT paper's
  Table 1 left, from QDT): the token at step ``t`` is the return-to-go
  ``RTG_t = sum_{t' >= t} r_t'`` of the data's step rewards; at test time it
  starts at the target and each step's reward is subtracted from it (TorchRL's
  ``TargetReturn(mode="reduce")`` on the env, see :meth:`DTPolicy.make_tensordict_primer`).
  Under delayed rewards (:meth:`~torchrl_lpt.data.TrajectoryDataset.delayed_rewards`)
  ``RTG_t`` is the final return at every step and an agent of that setting sees
  no reward before the end, so its token stays at the target: the final-return DT.
* ``"final"`` -- the final-return specification (the paper's Table 1 right /
  Table 2 setting): no step-wise rewards, so the token is the trajectory's final
  return ``y`` at *every* step; at test time it is the target ``y`` throughout.

Tokens are fed divided by ``return_scale``.

Training samples windows of ``K`` steps ending at a step drawn uniformly over the
dataset's steps; windows reaching before the episode start are left-padded with
zeros (observation, action and return-to-go), and padded steps carry no loss.
:class:`DTPolicy` acts with the same left-padded window, kept per env in the
tensordict (``TensorDictPrimer`` + ``InitTracker``) by the same :class:`~torchrl_lpt.rolling.RollingWindow`
as :class:`~torchrl_lpt.actor.LPTActor`, so both run in the same :func:`~torchrl_lpt.eval.evaluate`. TorchRL's env-side
``CatFrames`` recipe is not used because it would re-build the window on the env
and give a second code path for the evaluation.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn
from torchrl.data import Unbounded

from .._extras import require
from ..rolling import RollingWindow, discrete_action, window_timesteps, with_newest
from ..serialization import safe_load
from ._common import check_steps, config_from, run_steps

__all__ = ["DTConfig", "dt_config", "DTNet", "make_dt_actor", "sample_windows", "discrete_dt_loss", "DTPolicy", "DTResult",
           "train_dt", "load_dt"]


@dataclass
class DTConfig:
    """Decision Transformer settings (defaults: the DT paper's D4RL ones, K=20, 3 layers, 128 wide).

    conditioning: ``"rtg"`` (return-to-go from the step rewards, the standard DT) or
        ``"final"`` (the final return at every step).
    return_scale: return-to-go is fed as ``y / return_scale``; None takes the dataset's.
    action_bound: continuous actions are tanh-squashed into ``[-b, b]`` (TanhDelta);
        unused for discrete actions.
    """

    hidden: int = 128
    n_layers: int = 3
    n_heads: int = 1
    context_length: int = 20
    dropout: float = 0.1
    lr: float = 1e-4
    weight_decay: float = 1e-4
    warmup_ratio: float = 0.1
    batch_size: int = 64
    train_steps: int = 10_000
    grad_clip: float = 0.25
    return_scale: float | None = None
    action_bound: float = 1.0
    conditioning: str = "final"

    def __post_init__(self):
        if self.conditioning not in CONDITIONINGS:
            raise ValueError(f"DTConfig.conditioning must be one of {CONDITIONINGS}, got {self.conditioning!r}")


CONDITIONINGS = ("final", "rtg")


def dt_config(base: dict | None = None, overrides=()) -> DTConfig:
    """A :class:`DTConfig` from ``base`` fields and ``["key=value", ...]`` overrides (command-line style).

    Raises:
        KeyError: an unknown field (the message lists the known ones).
        ValueError: an override without ``=`` or a value of the wrong type.
    """
    return config_from(DTConfig, base, overrides)


def _require_transformers():
    require("transformers", "dt", "the DT baseline (TorchRL's DTActor is GPT-2)")


class DTNet(nn.Module):
    """``DTActor`` on normalised inputs: ``(observation, action, return_to_go) -> [B, K, act_dim]``.

    The output is the TanhDelta parameter for continuous actions, the logits for discrete ones.
    """

    def __init__(self, obs_dim: int, action_dim: int, cfg: DTConfig, *, obs_loc, obs_scale, return_scale: float):
        super().__init__()
        _require_transformers()
        from torchrl.modules import DecisionTransformer, DTActor

        config = DecisionTransformer.DTConfig(
            n_embd=cfg.hidden, n_layer=cfg.n_layers, n_head=cfg.n_heads, n_inner=4 * cfg.hidden, activation="relu",
            n_positions=max(1024, 3 * cfg.context_length), resid_pdrop=cfg.dropout, attn_pdrop=cfg.dropout,
        )
        self.actor = DTActor(obs_dim, action_dim, transformer_config=config)
        self.register_buffer("obs_loc", torch.as_tensor(obs_loc, dtype=torch.float32).clone())
        self.register_buffer("obs_scale", torch.as_tensor(obs_scale, dtype=torch.float32).clone())
        self.register_buffer("return_scale", torch.tensor(float(return_scale)))

    def forward(self, observation, action, return_to_go):
        return self.actor((observation - self.obs_loc) / self.obs_scale, action, return_to_go / self.return_scale)


def make_dt_actor(net: DTNet, action_bound: float = 1.0, *, discrete: bool = False):
    """TorchRL's DT actor over :class:`DTNet` (in keys observation / action / return_to_go).

    Continuous: ``ProbabilisticActor(TanhDelta)`` writing ``action``. Discrete: a
    ``TensorDictModule`` writing ``logits`` (:class:`DTPolicy` masks and picks the action).
    """
    from torchrl.modules import ProbabilisticActor, TanhDelta

    if discrete:
        return TensorDictModule(net, in_keys=["observation", "action", "return_to_go"], out_keys=["logits"])

    module = TensorDictModule(net, in_keys=["observation", "action", "return_to_go"], out_keys=["param"])
    return ProbabilisticActor(module, in_keys=["param"], out_keys=["action"], distribution_class=TanhDelta,
                              distribution_kwargs={"low": -action_bound, "high": action_bound})


def sample_windows(dataset, batch_size: int, context_length: int, generator: torch.Generator | None = None, *,
                   return_to_go: torch.Tensor | None = None):
    """``[B]`` windows of ``K`` steps (keys observation, action ``[B, K, *]``, return_to_go ``[B, K, 1]``, mask ``[B, K]``).

    The last step of each window is uniform over all steps of the dataset. The return-to-go
    token is ``return_to_go[traj, t]`` when that ``[n_traj, H_max]`` table is given (e.g.
    ``dataset.returns_to_go()``), else the trajectory's final return at every valid step
    (final-return specification); raw units, 0 on padded steps. Data with an
    ``action_mask`` also give it (``[B, K, n_actions]``, all True on padded steps).
    """
    data = dataset.data
    lengths = dataset.lengths
    traj = torch.multinomial(lengths.double(), batch_size, replacement=True, generator=generator)
    end = (torch.rand(batch_size, generator=generator) * lengths[traj]).long()  # in [0, L-1]
    idx = end[:, None] - context_length + 1 + torch.arange(context_length)  # [B, K]
    valid = idx >= 0
    rows, cols = traj[:, None].expand_as(idx), idx.clamp_min(0)
    obs = data["observation"][rows, cols] * valid[..., None]
    act = data["action"][rows, cols] * valid[..., None]
    if return_to_go is None:
        rtg = data["return"][traj][:, None, None].expand(-1, context_length, 1) * valid[..., None]
    else:
        if return_to_go.shape != data["mask"].shape:
            raise ValueError(f"return_to_go must be [n_traj, H_max] = {tuple(data['mask'].shape)}, "
                             f"got {tuple(return_to_go.shape)}")
        rtg = (return_to_go[rows, cols] * valid)[..., None]
    out = {"observation": obs, "action": act, "return_to_go": rtg.clone(), "mask": valid}
    if "action_mask" in data.keys():
        out["action_mask"] = data["action_mask"][rows, cols] | ~valid[..., None]
    return TensorDict(out, batch_size=[batch_size])


def discrete_dt_loss(actor, batch: TensorDictBase) -> torch.Tensor:
    """Mean cross-entropy of the data actions over the valid steps (illegal actions masked out)."""
    logits = actor(batch.select("observation", "action", "return_to_go").clone(False)).get("logits")
    if "action_mask" in batch.keys():
        logits = logits.masked_fill(~batch["action_mask"], float("-inf"))
    nll = torch.nn.functional.cross_entropy(logits.flatten(0, -2), batch["action"].argmax(-1).flatten(),
                                            reduction="none").view(batch["mask"].shape)
    mask = batch["mask"].float()
    return (nll * mask).sum() / mask.sum().clamp_min(1)


class DTPolicy(TensorDictModuleBase):
    """Acts with a trained DT from a left-padded window of the last ``K`` steps, kept per env.

    State keys: ``dt_obs`` ``[K-1, obs_dim]``, ``dt_action`` ``[K, act_dim]`` (the last ``K``
    actions, as the inference wrapper expects), ``dt_rtg`` ``[K-1, 1]`` (the tokens of the
    previous steps), ``dt_step`` ``[1]``. Needs ``InitTracker`` and
    :meth:`make_tensordict_primer` on the env (:func:`~torchrl_lpt.eval.evaluate` adds them).

    Args:
        actor: the :func:`make_dt_actor` module.
        target_return: ``y`` (data units): the return-to-go token of the first step.
        context_length: ``K``. obs_dim, action_dim: sizes.
        decrement: the standard DT's test-time rule: the token of step ``t`` is
            ``y - sum_{t' < t} r_t'``, the env's rewards so far, kept per env by TorchRL's
            ``TargetReturn(mode="reduce")`` under the key ``dt_return_to_go`` (which
            :meth:`make_tensordict_primer` adds). False: ``y`` at every step (final-return
            specification).
        discrete: the actor gives logits; the policy writes the one-hot of the most likely
            action, among the legal ones when the input has ``action_mask_key``.
        sample: discrete only: draw the action from the (masked) softmax instead of taking the
            most likely one (torch's global RNG). A return-conditioned policy that samples
            mixes the behaviours whose trajectories reached ``y``, lucky ones included -- the
            failure mode of DT under stochastic outcomes that ESPER and the LPT paper measure.
    """

    STATE_KEYS = ("dt_obs", "dt_action", "dt_rtg", "dt_step")
    RTG_KEY = "dt_return_to_go"

    def __init__(self, actor, *, target_return: float, context_length: int, obs_dim: int, action_dim: int,
                 discrete: bool = False, action_mask_key: str = "action_mask", sample: bool = False,
                 decrement: bool = False):
        super().__init__()
        from torchrl.modules import DecisionTransformerInferenceWrapper

        if not math.isfinite(float(target_return)):
            raise ValueError(f"target_return must be finite, got {target_return}")
        self.actor = actor
        if sample and not discrete:
            raise ValueError("sample=True needs discrete actions (the continuous head is deterministic)")
        self.discrete, self.action_mask_key, self.sample = bool(discrete), action_mask_key, bool(sample)
        self.wrapper = DecisionTransformerInferenceWrapper(actor, inference_context=context_length)
        if self.discrete:
            self.wrapper.set_tensor_keys(out_action="logits")
        self.target_return = float(target_return)
        self.decrement = bool(decrement)
        self.K, self.obs_dim, self.action_dim = context_length, obs_dim, action_dim
        self._window = RollingWindow("DTPolicy", self.state_specs(), windows=("dt_obs", "dt_action", "dt_rtg"),
                                     step="dt_step")
        self.in_keys = ["observation", "is_init", *self.STATE_KEYS, *([self.RTG_KEY] if self.decrement else [])]
        self.out_keys = ["action", *[("next", k) for k in self.STATE_KEYS]]

    def state_specs(self) -> dict:
        return {"dt_obs": Unbounded(shape=(self.K - 1, self.obs_dim)),
                "dt_action": Unbounded(shape=(self.K, self.action_dim)),
                "dt_rtg": Unbounded(shape=(self.K - 1, 1)),
                "dt_step": Unbounded(shape=(1,), dtype=torch.int64)}

    def make_tensordict_primer(self):
        """The env transforms this policy needs: its window state, and with ``decrement`` the return-to-go.

        The return-to-go is TorchRL's ``TargetReturn(y, mode="reduce")``: it starts
        at ``y`` on every reset and subtracts each step's ``reward``; the policy
        cannot do that itself because the reward arrives after it has acted and
        ``step_mdp`` drops it from the next step's input.
        """
        from torchrl.envs import Compose, TargetReturn

        primer = self._window.primer()
        if not self.decrement:
            return primer
        return Compose(primer, TargetReturn(self.target_return, mode="reduce", in_keys=["reward"],
                                            out_keys=[self.RTG_KEY]))

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        td, obs, _, state = self._window.begin(tensordict, observation_key="observation", obs_dim=self.obs_dim)
        N = obs.shape[0]
        valid = window_timesteps(state["dt_step"], self.K) >= 0  # [N, K]
        if self.decrement:
            if self.RTG_KEY not in td.keys():
                raise KeyError(f"DTPolicy(decrement=True) needs {self.RTG_KEY!r}: append the policy's "
                               "make_tensordict_primer() to the env (it holds TorchRL's TargetReturn)")
            current = td.get(self.RTG_KEY).reshape(N, 1).float()
        else:
            current = torch.full((N, 1), self.target_return)
        rtg = with_newest(state["dt_rtg"], current) * valid[..., None]  # [N, K, 1]
        out = self.wrapper(TensorDict({"observation": with_newest(state["dt_obs"], obs), "action": state["dt_action"],
                                       "return_to_go": rtg}, batch_size=[N]))
        if self.discrete:  # logits [N, n_actions] of the window's last step
            action = discrete_action(out.get("logits"), td.get(self.action_mask_key, None), self.sample).to(obs.dtype)
        else:
            action = out.get("action")
        td.set("action", action)
        newest = {"dt_obs": obs, "dt_action": action, "dt_rtg": current}
        return self._window.end(tensordict, td, self._window.advance(state, newest))


@dataclass
class DTResult:
    actor: nn.Module
    cfg: DTConfig
    obs_dim: int
    action_dim: int
    history: list
    wall_time: float
    discrete: bool = False
    reward_mode: str = "dense"

    def policy(self, target_return: float, *, sample: bool = False, decrement: bool | None = None) -> DTPolicy:
        """The acting policy for target ``y`` (data units).

        ``decrement`` (subtract the env's rewards from the token, :class:`DTPolicy`)
        defaults to True for ``conditioning="rtg"`` on dense rewards, and False for
        ``"final"`` and for delayed rewards: the agent of the delayed-reward setting
        is told no reward before the end, so its token stays at ``y``.
        """
        if decrement is None:
            decrement = self.cfg.conditioning == "rtg" and self.reward_mode != "delayed"
        return DTPolicy(self.actor, target_return=target_return, context_length=self.cfg.context_length,
                        obs_dim=self.obs_dim, action_dim=self.action_dim, discrete=self.discrete,
                        sample=sample, decrement=decrement).eval()

    def state_dict(self) -> dict:
        """Everything :func:`load_dt` needs to act again: weights (normalisation buffers included), config,
        sizes, and the training history and wall time."""
        return {"actor": self.actor.state_dict(), "config": asdict(self.cfg), "obs_dim": self.obs_dim,
                "action_dim": self.action_dim, "discrete": self.discrete, "reward_mode": self.reward_mode,
                "history": list(self.history), "wall_time": float(self.wall_time)}


_STATE_KEYS = ("actor", "config", "obs_dim", "action_dim")


def load_dt(source) -> DTResult:
    """A saved DT baseline back as a :class:`DTResult` (in eval mode), ready for ``.policy(target)``.

    ``source``: a :meth:`DTResult.state_dict` or the path of a file holding one (``torch.save``;
    e.g. ``seed0/dt.pt`` of ``examples/lpt_d4rl.py --baseline dt``). The observation
    normalisation and the return scale are buffers of the saved weights, so no dataset is needed.
    Files written before ``history`` / ``wall_time`` were saved load with ``[]`` / NaN.

    Raises:
        FileNotFoundError: no such file.
        UnsafeCheckpointError: (a ``ValueError``) the file needs full pickle (an older version's, or
            other objects), which is never used; ``python -m torchrl_lpt.checkpoint convert`` re-saves it.
        ValueError: the state is not a DT baseline's (e.g. a BC file, or an LPT checkpoint), or
            its weights do not fit its own config.
    """
    where = "state"
    if isinstance(source, (str, Path)):
        where = str(source)
        if not Path(source).is_file():
            raise FileNotFoundError(f"no DT baseline file {where}")
        source = safe_load(source)  # tensors and plain data only: opening a shared file runs no code
    if not isinstance(source, dict):
        raise ValueError(f"{where}: expected a DTResult.state_dict() (a dict), got {type(source).__name__}")
    missing = [k for k in _STATE_KEYS if k not in source]
    if missing:
        raise ValueError(f"{where} is not a DT baseline's state: missing {missing} (it has {sorted(source)}); "
                         "DT files are written by DTResult.state_dict()")
    cfg = dt_config(source["config"])
    obs_dim, action_dim = int(source["obs_dim"]), int(source["action_dim"])
    discrete = bool(source.get("discrete", False))
    # the buffers (obs_loc / obs_scale / return_scale) are placeholders here: the saved weights overwrite them
    net = DTNet(obs_dim, action_dim, cfg, obs_loc=torch.zeros(obs_dim), obs_scale=torch.ones(obs_dim), return_scale=1.0)
    actor = make_dt_actor(net, cfg.action_bound, discrete=discrete)
    try:
        actor.load_state_dict(source["actor"])
    except RuntimeError as e:
        raise ValueError(f"{where}: the saved DT weights do not fit the saved config ({e})") from None
    actor.eval()
    return DTResult(actor=actor, cfg=cfg, obs_dim=obs_dim, action_dim=action_dim,
                    history=list(source.get("history", [])), wall_time=float(source.get("wall_time", float("nan"))),
                    discrete=discrete, reward_mode=source.get("reward_mode", "dense"))


def train_dt(dataset, cfg: DTConfig | None = None, *, steps: int | None = None, seed: int = 0, logger=None,
             log_every: int = 100, progress: bool = True, callback=None) -> DTResult:
    """Train the DT baseline on a :class:`~torchrl_lpt.data.TrajectoryDataset`.

    Continuous actions: TorchRL's ``DTLoss`` (L2). Discrete actions: cross-entropy
    (:func:`discrete_dt_loss`), illegal actions masked where the data have ``action_mask``.
    ``cfg.conditioning="rtg"`` reads the dataset's step rewards (``dataset.returns_to_go()``).
    ``callback(steps_done, result)``, when given, runs after every step with the :class:`DTResult`
    being trained (its ``policy()`` acts with the current weights); ``True`` stops training there
    (``run_steps``).
    """
    from torchrl.objectives import DTLoss

    cfg = cfg or DTConfig()
    discrete = bool(dataset.discrete)
    total = check_steps(cfg.train_steps if steps is None else steps)
    torch.manual_seed(seed)
    scale = cfg.return_scale if cfg.return_scale is not None else dataset.return_scale
    net = DTNet(dataset.obs_dim, dataset.action_dim, cfg, obs_loc=dataset.obs_loc, obs_scale=dataset.obs_scale,
                return_scale=scale)
    actor = make_dt_actor(net, cfg.action_bound, discrete=discrete)
    rtg_table = dataset.returns_to_go() if cfg.conditioning == "rtg" else None
    loss_module = actor if discrete else DTLoss(actor, loss_function="l2", reduction="none")
    optimizer = torch.optim.AdamW(loss_module.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    warmup = max(int(cfg.warmup_ratio * total), 1)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: min((s + 1) / warmup, 1.0))

    def step_loss(step):
        batch = sample_windows(dataset, cfg.batch_size, cfg.context_length, return_to_go=rtg_table)
        if discrete:
            loss = discrete_dt_loss(actor, batch)
        else:
            per_elem = loss_module(batch)["loss"]  # [B, K, act_dim]
            mask = batch["mask"][..., None].expand_as(per_elem).float()
            loss = (per_elem * mask).sum() / mask.sum().clamp_min(1)
        return loss, {"train/dt_loss": loss}

    result = DTResult(actor=actor, cfg=cfg, obs_dim=dataset.obs_dim, action_dim=dataset.action_dim, history=[],
                      wall_time=0.0, discrete=discrete, reward_mode=dataset.reward_mode)
    t0 = time.perf_counter()
    result.history = run_steps("DT", total, step_loss, optimizer, loss_module, postfix={"loss": "train/dt_loss"},
                               grad_clip=cfg.grad_clip, scheduler=scheduler, logger=logger, log_every=log_every,
                               progress=progress,
                               callback=None if callback is None else lambda done: callback(done, result))
    result.wall_time = time.perf_counter() - t0
    actor.eval()
    return result
