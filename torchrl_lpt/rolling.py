"""The per-env state of a policy that acts from its last ``K`` steps, kept the TorchRL way.

:class:`~torchrl_lpt.actor.LPTActor` and :class:`~torchrl_lpt.baselines.dt.DTPolicy` both act from a
left-padded window of the last steps of each env. That window (oldest entry first) and the number of
steps taken travel in the tensordict as a recurrent state does: the policy declares their specs, a
``TensorDictPrimer`` (:meth:`RollingWindow.primer`) registers them on the env and zeroes them at reset,
``InitTracker`` marks each episode start with ``is_init``, and the policy reads the state at the root and
writes the next one under ``"next"``. :class:`RollingWindow` is that bookkeeping, once:

* :meth:`~RollingWindow.begin` -- the batch as ``[N]``, its observation checked, the state read (zeros
  where the tensordict has none), the windows and step counters of the envs with ``is_init`` zeroed;
* :func:`with_newest`, :func:`window_timesteps` -- the ``K``-step window ending at the current step and
  the timestep of each of its entries (negative: before the episode start, i.e. padding);
* :meth:`~RollingWindow.advance` / :meth:`~RollingWindow.end` -- the next state (each window pushed, the
  step counter + 1) written under ``"next"``, the batch shape restored;
* :func:`discrete_action` -- the one-hot of the most likely (or a sampled) legal action.
"""
from __future__ import annotations

from typing import Mapping, NamedTuple, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

__all__ = ["RollingWindow", "Acting", "with_newest", "push", "window_timesteps", "discrete_action"]


class Acting(NamedTuple):
    """What :meth:`RollingWindow.begin` gives a policy: the ``[N]`` batch, ``observation`` float ``[N, obs_dim]``,
    ``is_init`` bool ``[N]`` and ``state`` (key -> ``[N, *spec.shape]``, windows reset where ``is_init``)."""

    td: TensorDictBase
    observation: torch.Tensor
    is_init: torch.Tensor
    state: dict


class RollingWindow:
    """Per-env rolling windows and a step counter, read from and written to the tensordict.

    Args:
        who: the policy's name, for error messages.
        specs: key -> spec of one env's entry of every state key the policy keeps (windows, the step
            counter and any other per-env state, e.g. the plan); the primer registers them in this order.

    Keyword Args:
        windows: the keys among ``specs`` that are rolled windows ``[L, d]`` (oldest first).
        step: the key of the steps taken in the episode, int64 ``[1]``.
    """

    def __init__(self, who: str, specs: Mapping, *, windows: Sequence[str], step: str):
        unknown = [k for k in (*windows, step) if k not in specs]
        if unknown:
            raise KeyError(f"RollingWindow: {unknown} are not among the state keys {list(specs)}")
        self.who, self.specs, self.windows, self.step = who, dict(specs), tuple(windows), step

    @property
    def keys(self) -> tuple:
        return tuple(self.specs)

    def primer(self):
        """The ``TensorDictPrimer`` that registers (and zeroes at reset) the state on an env."""
        from torchrl.envs import TensorDictPrimer

        return TensorDictPrimer({k: spec.clone() for k, spec in self.specs.items()}, expand_specs=True)

    def begin(self, tensordict: TensorDictBase, *, observation_key: NestedKey, obs_dim: int,
              is_init_key: NestedKey = "is_init") -> Acting:
        """Read one acting step's inputs (see :class:`Acting`); the input tensordict keeps its own state."""
        if is_init_key not in tensordict.keys(True):
            raise KeyError(f"{self.who} needs {is_init_key!r}: append torchrl.envs.InitTracker() to the env "
                           "(and the policy's make_tensordict_primer() for its per-env state)")
        td = tensordict.reshape(-1) if len(tensordict.batch_size) != 1 else tensordict
        obs = td.get(observation_key).float()
        if obs.shape[-1] != obs_dim:
            raise ValueError(f"{self.who}: {observation_key!r} has {obs.shape[-1]} features, the model was "
                             f"trained on {obs_dim}")
        n, device = obs.shape[0], obs.device
        state = {k: td.get(k, None) for k in self.specs}
        for key, value in state.items():
            if value is None:  # a tensordict the primer has not seen (a hand-made first step)
                state[key] = self.specs[key].zero((n,)).to(device)
        is_init = td.get(is_init_key).reshape(n).bool()
        if is_init.any():  # a new episode: forget the window
            for key in (*self.windows, self.step):
                state[key] = state[key].clone()
                state[key][is_init] = 0
        return Acting(td, obs, is_init, state)

    def advance(self, state: Mapping, newest: Mapping) -> dict:
        """The next windows and step counter: each window with ``newest[key]`` ``[N, d]`` pushed, the step + 1."""
        out = {key: push(state[key], newest[key]) for key in self.windows}
        out[self.step] = state[self.step] + 1
        return out

    @staticmethod
    def end(tensordict: TensorDictBase, td: TensorDictBase, next_state: Mapping) -> TensorDictBase:
        """Write ``next_state`` under ``"next"`` of the ``[N]`` batch ``td``; give ``tensordict`` its shape back."""
        for key, value in next_state.items():
            td.set(("next", key), value)
        if len(tensordict.batch_size) != 1:
            tensordict.update(td.reshape(tensordict.batch_size))
        return tensordict


def with_newest(window: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``[N, L, *]`` window and ``[N, *]`` newest entry -> ``[N, L + 1, *]``."""
    return torch.cat([window, x[:, None]], 1)


def push(window: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """The window with ``x`` appended and its oldest entry dropped: ``[N, L, *]``."""
    return with_newest(window, x)[:, 1:]


def window_timesteps(step: torch.Tensor, length: int) -> torch.Tensor:
    """int64 ``[N, length]``: the episode timestep of each entry of the window ending at step ``step`` ``[N, 1]``
    (negative before the episode start: those entries are padding)."""
    n = step.shape[0]
    return step.reshape(n, 1) - (length - 1) + torch.arange(length, device=step.device)


def discrete_action(logits: torch.Tensor, action_mask: torch.Tensor | None, sample: bool) -> torch.Tensor:
    """One-hot ``[N, n_actions]`` of the most likely action (or one drawn from the softmax), illegal ones
    (``action_mask`` False) excluded."""
    if action_mask is not None:
        logits = logits.masked_fill(~action_mask.reshape(logits.shape).bool(), float("-inf"))
    index = torch.distributions.Categorical(logits=logits).sample() if sample else logits.argmax(-1)
    return torch.nn.functional.one_hot(index, logits.shape[-1]).to(logits.dtype)
