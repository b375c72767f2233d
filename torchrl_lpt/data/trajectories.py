"""``TrajectoryDataset``: whole trajectories and their returns, padded, with a replay buffer on top."""
from __future__ import annotations

import copy
from typing import Sequence

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import TensorDictReplayBuffer, TensorStorage
from torchrl.data.replay_buffers.samplers import RandomSampler, Sampler

from .episode import MIN_STD, Episode, check_episode, pad_episodes, return_normalisation
from .minari_io import refuse_all_zero
from .readers import DONE_KEYS, episodes_from_hdf5, episodes_from_minari, episodes_from_ted, load_minari_dataset
from .readers.kitchen import is_kitchen_dataset, kitchen_metadata
from .references import d4rl_reference_scores
from .sampling import STEP_KEYS, CropToLongest, LengthProportionalSampler

__all__ = ["TrajectoryDataset", "MIN_STD", "pad_episodes"]  # the last two: shared with data.memmap

# A feature whose std is below this is constant in the data: it is centred, not scaled.


class TrajectoryDataset:
    """Trajectory-return pairs ``(tau_i, y_i)``, right-padded to the longest trajectory.

    ``data`` is a ``TensorDict`` ``[n_traj]`` with the keys of docs/contracts.md:
    ``observation`` float32 ``[n_traj, H_max, obs_dim]``, ``action`` float32
    ``[n_traj, H_max, act_dim]`` (one-hot when discrete), ``action_mask`` bool
    ``[n_traj, H_max, n_actions]`` (discrete data that has one), ``return``
    float32 ``[n_traj]`` (sum of the step rewards, unscaled), ``mask`` bool
    ``[n_traj, H_max]``, ``length`` and ``traj_index`` int64 ``[n_traj]``.

    For the baselines (LPT reads none of these, and :meth:`replay_buffer` leaves
    the step rewards out): ``reward`` float32 ``[n_traj, H_max]`` step rewards
    (0 on padding; :meth:`delayed_rewards` moves each trajectory's total to its
    last step), and, where every trajectory's source says, ``terminated`` bool
    ``[n_traj]`` (the last step ended the task; False: truncated) and
    ``final_observation`` float32 ``[n_traj, obs_dim]`` (after the last action).
    :meth:`returns_to_go` and :meth:`transitions` are built from them.

    Normalisation statistics, for the model to store: ``obs_loc`` / ``obs_scale``
    float32 ``[obs_dim]`` (mean and std over valid steps; a constant feature gets
    scale 1; computed from ``data`` unless given as ``obs_loc`` / ``obs_scale``, as a dataset on
    disk does), ``return_loc`` / ``return_scale`` floats (the model uses
    ``(y - return_loc) / return_scale``).

    Build it with :meth:`from_minari`, :meth:`from_ted`, :meth:`from_hdf5` or
    :meth:`from_episodes`; train from :meth:`replay_buffer`. ``data`` may be memory-mapped
    files (:meth:`to_memmap` / :meth:`from_memmap`, :mod:`~torchrl_lpt.data.memmap`): the
    replay buffer then reads only the rows it samples.

    Examples:
        >>> ds = TrajectoryDataset.from_minari("torchrl_lpt/maze2d-umaze-v0")  # doctest: +SKIP
        >>> rb = ds.replay_buffer(64, sampler="length", latent_shape=(4, 16))  # doctest: +SKIP
        >>> batch = rb.sample()  # [64], padded to the batch's longest trajectory  # doctest: +SKIP
    """

    def __init__(self, data: TensorDict, *, n_actions: int | None = None, return_loc: float = 0.0,
                 return_scale: float = 1.0, metadata: dict | None = None, obs_loc: torch.Tensor | None = None,
                 obs_scale: torch.Tensor | None = None):
        self.data = data
        self.n_actions = n_actions
        self.return_loc = float(return_loc)
        self.return_scale = float(return_scale)
        self.metadata = dict(metadata or {})
        if obs_loc is not None and obs_scale is not None:  # known (a dataset on disk): no pass over the data
            self.obs_loc, self.obs_scale = obs_loc.float().clone(), obs_scale.float().clone()
        else:
            obs = data["observation"][data["mask"]].double()
            std = obs.std(0, unbiased=False)
            self.obs_loc = obs.mean(0).float()
            self.obs_scale = torch.where(std < MIN_STD, torch.ones_like(std), std).float()

    # ----------------------------------------------------------------- properties
    def __len__(self) -> int:
        return self.data.shape[0]

    @property
    def discrete(self) -> bool:
        return self.n_actions is not None

    @property
    def obs_dim(self) -> int:
        return self.data["observation"].shape[-1]

    @property
    def action_dim(self) -> int:
        """Width of ``action``: ``act_dim``, or ``n_actions`` for one-hot actions."""
        return self.data["action"].shape[-1]

    @property
    def max_length(self) -> int:
        """``H_max``, the padded length."""
        return self.data["mask"].shape[1]

    @property
    def returns(self) -> torch.Tensor:
        return self.data["return"]

    @property
    def lengths(self) -> torch.Tensor:
        return self.data["length"]

    @property
    def ref_scores(self) -> tuple[float, float] | None:
        """``(ref_min, ref_max)`` of the evaluation env, if the data carries them."""
        lo, hi = self.metadata.get("ref_min_score"), self.metadata.get("ref_max_score")
        return None if lo is None or hi is None else (float(lo), float(hi))

    @property
    def reward_mode(self) -> str:
        """``"dense"`` (the source's step rewards) or ``"delayed"`` (:meth:`delayed_rewards`)."""
        return self.metadata.get("reward_mode", "dense")

    def check_trainable(self) -> None:
        """Raise ``ValueError`` if LPT cannot learn from these returns: all of them are equal.

        LPT ties each trajectory to its return through ``p_gamma(y | z)``; with one
        return value for every trajectory that head has nothing to fit and a planning
        target ``y`` carries no information. (Trajectories shorter than the context
        ``K`` are fine: the window then covers the whole trajectory.)
        """
        if len(self) and bool((self.returns == self.returns[0]).all()):
            raise ValueError(
                f"{self.metadata.get('source', 'dataset')}: every one of the {len(self)} trajectories has return "
                f"{self.returns[0].item():g}; LPT learns plans from trajectory-return pairs whose returns "
                "differ (a constant return leaves p(y|z) nothing to fit and makes the planning target meaningless)"
            )

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(n_traj={len(self)}, max_length={self.max_length}, obs_dim={self.obs_dim}, "
                f"action_dim={self.action_dim}, discrete={self.discrete}, "
                f"return_mean={self.returns.mean().item():.3f}, source={self.metadata.get('source')!r})")

    # --------------------------------------------------------------- constructors
    @classmethod
    def from_episodes(cls, episodes: Sequence[Episode], *, n_actions: int | None = None, source: str = "episodes",
                      return_loc: float | None = None, return_scale: float | None = None,
                      metadata: dict | None = None) -> "TrajectoryDataset":
        """Pad a list of :class:`~torchrl_lpt.data.episode.Episode`.

        Keyword Args:
            n_actions: number of discrete actions (None: continuous).
            source: names the data in error messages and ``metadata["source"]``.
            return_loc, return_scale: return normalisation (:func:`return_normalisation`); None:
                ``metadata["return_scale"]``, else the official LPT scale of the dataset family
                (maze2d 100, locomotion 1000, ...; ``loc`` 0), else the returns' mean and std.
        """
        if not len(episodes):
            raise ValueError(f"{source}: no trajectories (empty dataset)")
        for i, ep in enumerate(episodes):
            check_episode(ep, episodes[0], f"{source}: trajectory {i}")
        refuse_all_zero(source, [a for ep in episodes for a in (ep.observation, ep.action)])
        metadata = {**(metadata or {}), "source": source}
        return_loc, return_scale = return_normalisation([float(np.sum(ep.reward)) for ep in episodes],
                                                        source=source, metadata=metadata, return_loc=return_loc,
                                                        return_scale=return_scale)
        return cls(pad_episodes(episodes), n_actions=n_actions, return_loc=return_loc, return_scale=return_scale,
                   metadata=metadata)

    @classmethod
    def from_minari(cls, dataset_id: str, root=None, download: bool = False, **kwargs) -> "TrajectoryDataset":
        """Read a Minari dataset from the local root (see :func:`~torchrl_lpt.data.minari_io.resolve_root`).

        Args:
            dataset_id: e.g. ``"torchrl_lpt/maze2d-medium-v0"`` or ``"D4RL/pointmaze/medium-v2"``.
            root: the Minari root; default ``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``.
            download: download through ``minari`` when not stored locally (needs a network).
            **kwargs: ``return_loc`` / ``return_scale`` of :meth:`from_episodes`.

        The dataset's metadata (``ref_min_score`` / ``ref_max_score``, our
        generator's settings under ``"torchrl_lpt"``) lands in ``metadata``. Franka Kitchen data
        (Minari's ``D4RL/kitchen/*``) return the number of target tasks completed
        (:mod:`~torchrl_lpt.data.readers.kitchen`) and carry ``kitchen_tasks`` and D4RL's
        reference scores 0 / 4.
        """
        dataset = load_minari_dataset(dataset_id, root, download)
        episodes, n_actions = episodes_from_minari(dataset)
        raw = dataset.storage.metadata
        metadata = {k: v for k, v in raw.items() if k not in ("observation_space", "action_space", "torchrl_lpt")}
        metadata.update(raw.get("torchrl_lpt") or {})  # our generator's settings
        if is_kitchen_dataset(dataset):  # returns are task counts: D4RL's references, the tasks for the eval env
            metadata.update(kitchen_metadata(dataset))
        return cls.from_episodes(episodes, n_actions=n_actions, source=dataset_id, metadata=metadata, **kwargs)

    @classmethod
    def from_ted(cls, data, *, episode_key=None, traj_key=None, observation_keys=("observation",),
                 action_key="action", reward_key=("next", "reward"), done_keys=None, action_mask_key="action_mask",
                 discrete: bool | None = None, n_actions: int | None = None, drop_incomplete: bool = False,
                 **kwargs) -> "TrajectoryDataset":
        """Build from TorchRL's step-wise data, in one call: ``[N]`` or ``[B, T]`` TED tensordicts
        (a collector's output, ``env.rollout``), a TorchRL replay buffer (any sampler, e.g.
        ``SliceSampler``; read whole) or its storage.

        Whole episodes become trajectory-return rows (``.data``, the keys of docs/contracts.md);
        LPT needs whole trajectories because ``y`` is the return of the whole trajectory and the
        posterior of ``z`` sums the likelihood of all its steps (docs/contracts.md).
        See :func:`~torchrl_lpt.data.readers.ted.episodes_from_ted` for the arguments
        (``traj_key``: the episode id, as ``SliceSampler`` names it; ``done_keys``);
        ``**kwargs`` go to :meth:`from_episodes`.
        """
        episodes, n_actions = episodes_from_ted(data, episode_key=episode_key, traj_key=traj_key,
                                                observation_keys=observation_keys, action_key=action_key,
                                                reward_key=reward_key, done_keys=DONE_KEYS if done_keys is None
                                                else done_keys, action_mask_key=action_mask_key,
                                                discrete=discrete, n_actions=n_actions,
                                                drop_incomplete=drop_incomplete)
        kwargs.setdefault("source", "TED data")
        return cls.from_episodes(episodes, n_actions=n_actions, **kwargs)

    @classmethod
    def from_hdf5(cls, path, *, d4rl_name: str | None = None, **kwargs) -> "TrajectoryDataset":
        """Build from a D4RL-style HDF5 file (``observations, actions, rewards, terminals, timeouts``).

        Keyword Args:
            d4rl_name: the D4RL env name of the file (e.g. ``"maze2d-medium-v1"``):
                attaches D4RL's published reference scores and the official
                return scale.
            **kwargs: go to :meth:`from_episodes`.
        """
        metadata = dict(kwargs.pop("metadata", None) or {})
        if d4rl_name is not None:
            metadata["ref_min_score"], metadata["ref_max_score"] = d4rl_reference_scores(d4rl_name)
        kwargs.setdefault("source", d4rl_name or str(path))
        return cls.from_episodes(episodes_from_hdf5(path), metadata=metadata, **kwargs)

    # ------------------------------------------------------------ step rewards
    def delayed_rewards(self) -> "TrajectoryDataset":
        """The same trajectories with each one's total reward moved to its last valid step.

        The delayed-reward setting of the DT paper (Chen et al. 2021, Sec. 5.3): an
        agent is told only the final return. ``reward[i, length_i - 1] = return[i]``
        and 0 elsewhere, so each trajectory's total is kept exactly; ``return`` (all
        LPT reads), observations, actions and normalisation are unchanged and
        shared with this dataset. ``metadata["reward_mode"]`` becomes ``"delayed"``.
        """
        self._require_rewards("delayed_rewards()")
        data = self.data.copy()  # shallow: shares every tensor but the new reward
        reward = torch.zeros_like(data["reward"])
        rows = torch.arange(len(self))
        reward[rows, self.lengths - 1] = data["return"]
        data["reward"] = reward
        out = copy.copy(self)
        out.data, out.metadata = data, {**self.metadata, "reward_mode": "delayed"}
        return out

    def returns_to_go(self) -> torch.Tensor:
        """``RTG[i, t] = sum_{t' >= t} reward[i, t']`` (undiscounted, raw units), float32 ``[n_traj, H_max]``.

        Summed in float64 (so ``RTG[:, 0]`` matches ``return`` to float32
        precision over 1000-step trajectories); 0 on padding.
        """
        self._require_rewards("returns_to_go()")
        reward = self.data["reward"].double() * self.data["mask"]
        return reward.flip(1).cumsum(1).flip(1).float() * self.data["mask"]

    def transitions(self) -> TensorDict:
        """The trajectories as TED transitions ``[N]`` (``N`` = number of valid steps), for CQL / IQL.

        Keys: ``observation`` ``[N, obs_dim]``, ``action`` ``[N, act_dim]``,
        ``traj_index``, ``step`` int64 ``[N]``, and under ``"next"``:
        ``observation``, ``reward`` float32 ``[N, 1]`` (this dataset's step
        rewards, so sparse after :meth:`delayed_rewards`), ``terminated``,
        ``truncated``, ``done`` bool ``[N, 1]``.

        Only the last step of a trajectory can be done: ``terminated`` there when
        the source says the task ended, else ``truncated`` (a timeout is not a
        termination: a value target still bootstraps from the next state). The
        next observation of a last step is ``final_observation``; where the
        source does not give it (D4RL HDF5 files without ``next_observations``)
        the last step's own observation stands in, so that its reward (all of it,
        under delayed rewards) stays in the data.

        Raises:
            ValueError: the source did not say which trajectories terminated.
        """
        self._require_rewards("transitions()")
        if "terminated" not in self.data.keys():
            raise ValueError(f"{self.metadata.get('source')!r}: the trajectories carry no 'terminated' flags, so "
                             "terminations cannot be told from truncations; build the episodes with "
                             "Episode(..., terminated=...) or read a source that records them")
        data, mask = self.data, self.data["mask"]
        n_steps = int(self.lengths.sum())
        obs = data["observation"][mask]  # [N, obs_dim], trajectory by trajectory, time order
        step = torch.arange(self.max_length).expand_as(mask)[mask]
        traj = data["traj_index"][:, None].expand_as(mask)[mask]
        last = step == self.lengths[traj] - 1  # [N]
        next_obs = torch.cat([obs[1:], obs[-1:]])  # the following row, valid wherever not last
        final = data["final_observation"] if "final_observation" in data.keys() else data["observation"][
            torch.arange(len(self)), self.lengths - 1]
        next_obs[last] = final
        terminated = last & data["terminated"][traj]
        return TensorDict(
            {
                "observation": obs,
                "action": data["action"][mask],
                "traj_index": traj,
                "step": step,
                "next": {
                    "observation": next_obs,
                    "reward": data["reward"][mask][:, None],
                    "terminated": terminated[:, None],
                    "truncated": (last & ~terminated)[:, None],
                    "done": last[:, None],
                },
            },
            batch_size=[n_steps],
        )

    def _require_rewards(self, what: str) -> None:
        if "reward" not in self.data.keys():
            raise ValueError(f"{what} needs the step rewards ('reward' [n_traj, H_max]) in the dataset's data; "
                             f"{self.metadata.get('source')!r} has keys {sorted(self.data.keys())}")

    # -------------------------------------------------------------- replay buffer
    def replay_buffer(self, batch_size: int, sampler: str | Sampler = "uniform",
                      latent_shape: Sequence[int] | None = None, crop: bool = True, keys=None) -> TensorDictReplayBuffer:
        """A replay buffer whose rows are this dataset's trajectories.

        Args:
            batch_size: trajectories per sample.
            sampler: ``"uniform"`` (each trajectory equally likely), ``"length"``
                (probability proportional to length, the official code's
                default), or any TorchRL ``Sampler``.
            latent_shape: when given, the storage also holds the persistent
                Langevin chains: ``z0_chain`` zeros ``[n_traj, *latent_shape]`` and
                ``z0_chain_valid`` False ``[n_traj]``, written back with
                ``rb.storage.set(sample["index"], ...)`` (see
                :func:`torchrl_lpt.write_back_chains`).
            crop: crop each batch's step keys to the batch's longest trajectory.
            keys: the keys to store the columns under, so that a loss whose keys were remapped
                (``loss.set_keys(observation=("agent", "obs"), ...)``) reads the rows as they are: an
                :class:`~torchrl_lpt.LPTLoss` (its ``tensor_keys``), its ``tensor_keys``, or a dict
                with some of the loss's key names (``observation``, ``action``, ``action_mask``,
                ``return_``, ``mask``, ``traj_index``, ``chain``, ``chain_valid``). None: the
                dataset's own names (the loss's defaults).

        Returns:
            a ``TensorDictReplayBuffer`` over a ``TensorStorage`` of ``[n_traj]``
            rows; samples are ``[batch_size]`` tensordicts with the keys of
            ``data`` (renamed by ``keys``) plus ``index`` (storage row).
        """
        # shallow: shares the step tensors, owns its chain columns; LPT learns from
        # (trajectory, return) pairs only, so the step rewards stay out of its batches
        rows = self.data.exclude("reward")
        if latent_shape is not None:
            rows["z0_chain"] = torch.zeros(len(self), *latent_shape)
            rows["z0_chain_valid"] = torch.zeros(len(self), dtype=torch.bool)
        names = _column_keys(keys)
        for column, key in names.items():  # under the loss's keys (the step tensors stay shared)
            if column in rows.keys():
                value = rows.get(column)
                del rows[column]
                rows.set(key, value)
        if sampler == "uniform":
            sampler = RandomSampler()
        elif sampler == "length":
            sampler = LengthProportionalSampler(self.lengths)
        elif not isinstance(sampler, Sampler):
            raise ValueError(f"sampler must be 'uniform', 'length' or a torchrl Sampler, got {sampler!r}")
        rb = TensorDictReplayBuffer(storage=TensorStorage(rows), sampler=sampler, batch_size=batch_size)
        if crop:
            rb.append_transform(CropToLongest(step_keys=[names.get(k, k) for k in STEP_KEYS]))
        return rb

    # ------------------------------------------------------------------ on disk
    def to_memmap(self, path, *, chunk: int = 256) -> "TrajectoryDataset":
        """Write this dataset to ``path`` as memory-mapped files; returns it read back from there.

        See :func:`torchrl_lpt.data.memmap.save_memmap`.
        """
        from .memmap import save_memmap

        return TrajectoryDataset.from_memmap(save_memmap(self, path, chunk=chunk))

    @classmethod
    def from_memmap(cls, path) -> "TrajectoryDataset":
        """The dataset in the folder ``path`` (written by :meth:`to_memmap` or
        :func:`~torchrl_lpt.data.memmap.write_memmap`), its trajectories left on disk: memory-mapped,
        read as they are indexed (:func:`~torchrl_lpt.data.memmap.read_memmap`)."""
        from .memmap import read_memmap

        data, info = read_memmap(path)
        return cls(data, n_actions=info["n_actions"], return_loc=info["return_loc"], return_scale=info["return_scale"],
                   metadata=info["metadata"], obs_loc=torch.tensor(info["obs_loc"]),
                   obs_scale=torch.tensor(info["obs_scale"]))

    @property
    def on_disk(self) -> bool:
        """The trajectories are memory-mapped files (read row by row as batches are sampled)."""
        from tensordict.memmap import MemoryMappedTensor

        return all(isinstance(v, MemoryMappedTensor) for v in self.data.values(True, True))

    # --------------------------------------------------------------------- splits
    def split(self, heldout_fraction: float, seed: int = 0) -> tuple["TrajectoryDataset", "TrajectoryDataset"]:
        """``(train, heldout)``: a random ``heldout_fraction`` of the trajectories set aside.

        Both keep this dataset's return normalisation and metadata, so a model trained on
        ``train`` sees ``heldout`` in the same units; observation statistics are the
        training part's. ``traj_index`` is renumbered ``0..n-1`` in each part.
        """
        if not 0 < heldout_fraction < 1:
            raise ValueError(f"heldout_fraction must be in (0, 1), got {heldout_fraction}")
        n_held = int(round(heldout_fraction * len(self)))
        if n_held < 2 or len(self) - n_held < 1:
            raise ValueError(f"heldout_fraction={heldout_fraction} of {len(self)} trajectories leaves "
                             f"{n_held} held out and {len(self) - n_held} for training; need >= 2 and >= 1")
        order = torch.randperm(len(self), generator=torch.Generator().manual_seed(seed))
        parts = []
        for rows in (order[n_held:].sort().values, order[:n_held].sort().values):
            data = self.data[rows].clone()
            data["traj_index"] = torch.arange(len(rows))
            parts.append(TrajectoryDataset(data, n_actions=self.n_actions, return_loc=self.return_loc,
                                           return_scale=self.return_scale, metadata=self.metadata))
        return parts[0], parts[1]


# The loss's key names (LPTLoss._AcceptedKeys) of the columns a replay buffer stores -> the column names.
_COLUMNS = {"observation": "observation", "action": "action", "action_mask": "action_mask", "return_": "return",
            "mask": "mask", "traj_index": "traj_index", "chain": "z0_chain", "chain_valid": "z0_chain_valid"}


def _column_keys(keys) -> dict:
    """``{column: key}`` for the columns that ``keys`` (a loss, its ``tensor_keys`` or a dict of the loss's
    key names) stores elsewhere than under their own name."""
    if keys is None:
        return {}
    keys = getattr(keys, "tensor_keys", keys)
    if not isinstance(keys, dict):
        keys = {name: getattr(keys, name) for name in _COLUMNS if hasattr(keys, name)}
    unknown = sorted(set(keys) - set(_COLUMNS))
    if unknown:
        raise ValueError(f"replay_buffer(keys=...): unknown key names {unknown}; expected some of {sorted(_COLUMNS)} "
                         "(the names of LPTLoss.set_keys)")
    return {_COLUMNS[name]: key for name, key in keys.items() if key != _COLUMNS[name]}
