"""How the loss and the actor find their way around the three modules.

The default path talks to the modules through tensordicts: ``prior`` reads its one
in-key (``z0``) and writes the latent, which ``trajectory_generator`` and
``return_head`` read by key (any ``TensorDictModuleBase``: a ``TensorDictModule``,
a ``TensorDictSequential`` with extra modules in front, ...). Two things keys
cannot carry are found as *parts*, the first (outermost) plain ``nn.Module``
inside that has the method:

* the action likelihood ``step_log_prob(action_pred, action, mask, action_mask) -> [B, T]``
  (:class:`~torchrl_lpt.modules.TrajectoryGenerator`), with its ``latent_shape``;
* the return likelihood ``prediction_log_prob(return_pred, y) -> [B]``
  (:class:`~torchrl_lpt.modules.ReturnHead`), with ``return_loc`` / ``return_scale``.
"""
from __future__ import annotations

import torch
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

__all__ = ["find_part", "single_in_key", "latent_key", "output_key"]


def find_part(module: torch.nn.Module, attr: str, role: str, what: str) -> torch.nn.Module:
    """The outermost non-tensordict submodule of ``module`` that has ``attr``; ``TypeError`` naming ``role`` if none."""
    for m in module.modules():
        if not isinstance(m, TensorDictModuleBase) and hasattr(m, attr):
            return m
    raise TypeError(f"{role} must contain a module with {attr} ({what}); got {type(module).__name__} "
                    f"with modules {sorted({type(m).__name__ for m in module.modules()})}")


def single_in_key(module: TensorDictModuleBase, role: str) -> NestedKey:
    keys = list(module.in_keys)
    if len(keys) != 1:
        raise ValueError(f"{role} must read exactly one key (z0), it reads {keys}")
    return keys[0]


def latent_key(prior: TensorDictModuleBase, consumer: TensorDictModuleBase, role: str) -> NestedKey:
    """The key that ``prior`` writes and ``consumer`` reads: the latent ``z``."""
    shared = [k for k in consumer.in_keys if k in prior.out_keys]
    if len(shared) != 1:
        raise ValueError(f"{role} must read exactly one of the prior's out_keys {list(prior.out_keys)} (the latent "
                         f"z); its in_keys are {list(consumer.in_keys)}")
    return shared[0]


def output_key(module: TensorDictModuleBase, key: NestedKey | None, role: str) -> NestedKey:
    """``key`` if the module writes it, the module's last out-key when ``key`` is None."""
    if key is None:
        return module.out_keys[-1]
    if key not in module.out_keys:
        raise KeyError(f"{role} does not write {key!r}; its out_keys are {list(module.out_keys)} (set the key "
                       "to one of them)")
    return key
