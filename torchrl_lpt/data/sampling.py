"""Replay-buffer parts for whole-trajectory buffers: length-proportional sampling, cropping."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.envs import Transform

from ..serialization import safe_load

__all__ = ["STEP_KEYS", "LengthProportionalSampler", "CropToLongest"]

# Keys with a time dimension (dim 1) in a trajectory batch (docs/contracts.md).
STEP_KEYS = ("observation", "action", "action_mask", "reward", "mask")
_WEIGHTS_FILE = "length_proportional_weights.pt"


class LengthProportionalSampler(Sampler):
    """Draws storage rows with probability proportional to a fixed weight, with replacement.

    With the trajectory lengths as weights, every *step* of the dataset is
    equally likely to be in a batch, as in the official LPT code
    (``sample_by_length``) and Decision Transformer.

    Args:
        weights: ``[n_rows]`` non-negative weights, one per storage row.
    """

    requires_shared_state = False

    def __init__(self, weights: torch.Tensor):
        weights = torch.as_tensor(weights, dtype=torch.float64)
        if weights.ndim != 1 or not len(weights) or (weights < 0).any() or not weights.sum() > 0:
            raise ValueError(f"weights must be a non-empty 1-D tensor of non-negative values with a positive sum, got {weights}")
        self.weights = weights

    def sample(self, storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        if len(storage) != len(self.weights):
            raise RuntimeError(f"the storage holds {len(storage)} rows but the sampler has {len(self.weights)} weights")
        index = torch.multinomial(self.weights, batch_size, replacement=True, generator=self._rng)
        return index, {}

    def _empty(self):
        pass

    def dumps(self, path):
        """Write the weights under ``path`` (a folder): ``rb.dumps`` saves the sampler with the storage."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        torch.save(self.state_dict(), path / _WEIGHTS_FILE)

    def loads(self, path):
        """Read the weights :meth:`dumps` wrote (``rb.loads``); ``FileNotFoundError`` naming the file if absent."""
        file = Path(path) / _WEIGHTS_FILE
        if not file.is_file():
            raise FileNotFoundError(f"{file} not found: not a folder written by LengthProportionalSampler.dumps")
        self.load_state_dict(safe_load(file))

    def state_dict(self) -> dict[str, Any]:
        return {"weights": self.weights}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.weights = torch.as_tensor(state_dict["weights"], dtype=torch.float64)


class CropToLongest(Transform):
    """Replay-buffer transform: crop a sampled batch's step keys to its longest valid length.

    A batch ``[B]`` of trajectories padded to the dataset's ``H_max`` becomes
    padded to ``max(length)`` of the batch: same values, less compute.

    Keyword Args:
        length_key: ``[B]`` valid lengths. Default ``"length"``.
        step_keys: keys whose dim 1 is time (nested keys fine). Default :data:`STEP_KEYS`.
    """

    def __init__(self, *, length_key="length", step_keys=STEP_KEYS):
        super().__init__(in_keys=[], out_keys=[])
        self.length_key = length_key
        self.step_keys = tuple(step_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        longest = int(tensordict.get(self.length_key).max())
        present = set(tensordict.keys(True))  # nested step keys too, e.g. ("agent", "obs")
        for key in self.step_keys:
            if key in present:
                tensordict.set(key, tensordict.get(key)[:, :longest])
        return tensordict

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict
