"""``LPTLoss``: maximum-likelihood learning of the Latent Plan Transformer (Algorithm 1)."""
from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import NamedTuple

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from .langevin import (OFFICIAL_LANGEVIN_STEP, RowChunks, eval_mode, frozen_parameters, langevin_sample,
                       standard_normal_log_prob)
from .modules.wiring import find_part, latent_key, single_in_key

__all__ = ["LPTLoss", "length_groups"]

REDUCTIONS = ("mean", "sum", "none")
_compiling = torch.compiler.is_compiling  # True while dynamo traces (a name of its own: tests patch it here)
# What one more group of rows costs (bucket_by_length), in padded steps of one row: the modules' fixed
# work per call. On a CPU 384-1 024 did best on the walker2d model of docs/performance.md ("Trajectories
# of unequal length"); elsewhere a call's launch cost is larger and only much padding is worth a group.
GROUP_OVERHEAD_STEPS = {"cpu": 512}
_OTHER_DEVICE_OVERHEAD_STEPS = 4096


def length_groups(lengths: list[int], overhead: float, max_cuts: int = 64) -> list[tuple[list[int], int]]:
    """Rows grouped by their valid length: ``[(rows, longest length in the group)]``, the partition of the rows
    sorted by length (longest first) whose ``sum over groups (rows x longest) + overhead x groups`` is least
    (exact dynamic programme; with more than ``max_cuts`` rows, groups start at every ``B / max_cuts``-th row
    only). Equal lengths give one group."""
    order = sorted(range(len(lengths)), key=lambda i: -lengths[i])
    l = [lengths[i] for i in order]
    B = len(l)
    stride = max(1, -(-B // max_cuts))
    cuts = list(range(0, B, stride)) + [B]
    best = {0: (0.0, None)}  # cut position -> (least cost of the rows before it, previous cut)
    for j in cuts[1:]:
        best[j] = min((best[i][0] + (j - i) * l[i] + overhead, i) for i in cuts if i < j)
    groups, j = [], B
    while j:
        i = best[j][1]
        groups.append(([order[r] for r in range(i, j)], l[i]))
        j = i
    return groups[::-1]


class _Batch(NamedTuple):
    """What one forward reads from the input, validated once."""

    modules_td: TensorDictBase  # [B]: the entries the modules read, under the keys they read
    action: torch.Tensor  # [B, T, action_dim], the likelihood's target
    y: torch.Tensor  # [B]
    mask: torch.Tensor | None  # [B, T] bool
    action_mask: torch.Tensor | None
    n_valid: torch.Tensor  # number of valid steps in the batch (a 0-dim tensor: no host sync)


def _rows(batch: _Batch, rows: slice) -> _Batch:
    """The trajectories ``rows`` of ``batch`` (views; ``n_valid`` stays the batch's)."""
    pick = (lambda x: None if x is None else x[rows])
    return _Batch(batch.modules_td[rows], batch.action[rows], batch.y[rows], pick(batch.mask),
                  pick(batch.action_mask), batch.n_valid)


def _check_right_padded(mask: torch.Tensor, key) -> None:
    """``mask`` ``[B, T]``: every row is some valid steps, then padding (the contract), never empty."""
    empty = (~mask.any(1)).nonzero().flatten().tolist()
    if empty:
        raise ValueError(f"LPTLoss: {key!r} rows {empty[:10]} have no valid step (all False); a trajectory "
                         "needs at least one step")
    # a valid step right after a padded one: left padding or a hole
    late = (mask[:, 1:] & ~mask[:, :-1]).any(1).nonzero().flatten().tolist()
    if late:
        row = late[0]
        first_pad = int((~mask[row]).nonzero()[0])
        raise ValueError(f"LPTLoss: {key!r} rows {late[:10]} are not right-padded (row {row}: step {first_pad} is "
                         "padding but a later step is valid); valid steps come first, padding after "
                         "(docs/contracts.md)")


class LPTLoss(LossModule):
    r"""Latent Plan Transformer loss.

    Presented in `"Latent Plan Transformer for Trajectory Abstraction: Planning as
    Latent Space Inference" <https://arxiv.org/abs/2402.04647>`_ (Kong et al., NeurIPS 2024).

    For each trajectory of the batch, ``forward`` samples ``z0 ~ p(z0 | tau, y)``
    with short-run Langevin dynamics (``N`` steps of size ``s``), starting from
    the trajectory's persistent chain when the batch carries one, else from
    noise. Then, at the sampled (detached) ``z0``, it returns the negative
    log-likelihoods whose gradient is the MLE gradient of eq. (grad):

    * ``loss_action`` = ``-sum_t log p_beta(a_t | ..., z) / n_valid_steps``;
    * ``loss_return`` = ``return_weight * -mean log p_gamma(y | z)``;

    with ``z = U_alpha(z0)`` so that the prior's parameters learn too. The
    posterior target is the exact ``log p0(z0) + log p_gamma(y|z) + sum_t log
    p_beta(a_t|...,z)`` over *all* valid steps.

    The three modules are called through tensordicts, wired by their keys: the
    loss writes ``z0`` under the prior's one in-key, the prior writes the latent
    that the generator and the return head read, and the loss reads their outputs
    ``action_pred`` / ``return_pred`` (:attr:`tensor_keys`). The modules read the
    batch's entries under their own in-keys; a module key that is the default name of a
    loss key (``"observation"``, ``"action"``, ``"action_mask"``) and is not in the batch
    reads the remapped key, so ``loss.set_keys(observation=("agent", "obs"))`` alone
    works with modules built with default keys. Any ``TensorDictModuleBase`` fits (a
    ``TensorDictSequential`` with a normalisation in front, a flow prior, ...), as long
    as it contains the likelihood: a ``step_log_prob`` part in the generator and a
    ``prediction_log_prob`` part in the return head (:mod:`torchrl_lpt.modules.wiring`).
    One fast path keeps a method interface: with a plain ``TensorDictModule`` around a
    module with ``log_prob_fn`` (:class:`~torchrl_lpt.modules.TrajectoryGenerator`),
    the sampler computes the ``z``-independent prefix of the generator once per batch.

    Args:
        prior: ``TensorDictModule`` ``z0 -> z`` (e.g. :func:`~torchrl_lpt.modules.make_prior`).
        trajectory_generator: ``(observation, action, z) -> action_pred`` by keys
            (e.g. :func:`~torchrl_lpt.modules.make_trajectory_generator`).
        return_head: ``z -> return_pred`` by keys (e.g. :func:`~torchrl_lpt.modules.make_return_head`).

    Keyword Args:
        langevin_steps (int): ``N`` for chains started from noise. Default 15 (paper).
        langevin_steps_persistent (int): ``N`` for chains warm-started from their
            stored state. Default 2 (paper).
        langevin_step_size (float): ``s`` of the paper's update ``z + s grad + sqrt(2s) eps``.
            Default 0.045 (:data:`~torchrl_lpt.langevin.OFFICIAL_LANGEVIN_STEP`): the tables'
            0.3 is the official code's step in ``z + s^2/2 grad + s eps``, i.e. ``0.3^2 / 2`` here.
        langevin_noise (bool): add the Langevin noise. Default True.
        langevin_grad_clip (float, optional): per-chain gradient norm clip in the sampler.
        return_weight (float): weight of ``loss_return``. Default 0.25 (official code).
        reduction (str): ``"mean"`` (default), ``"sum"`` or ``"none"``, as in TorchRL's losses.
            ``"none"`` returns a ``[B]`` tensordict of per-trajectory terms:
            ``loss_action[i] = -sum_t log p_beta(a_{i,t}) / mean_length`` (every step weighs the
            same, so its mean over the batch is the ``"mean"`` loss and its sum the ``"sum"``
            loss), ``loss_return[i] = -return_weight * log p_gamma(y_i | z_i)`` and the
            diagnostics per trajectory.
        langevin_chunk (int, optional): the sampler evaluates the batch this many trajectories at a time
            (each trajectory's posterior is its own: the same ``z0``, to float rounding), so its memory is
            one chunk's graph instead of the batch's. Default None: the whole batch at once.
        bucket_by_length (bool): run the trajectories of a padded batch in groups of similar length, each
            cut to its longest (:func:`length_groups`), where that saves compute: a trajectory's terms do
            not read the padding after it, so the values and gradients are the batch's (to float
            rounding) at a fraction of the work when lengths differ (locomotion: about 2.7x fewer padded
            steps, docs/performance.md). Needs the documented generator (a ``TensorDictModule`` of a
            :class:`~torchrl_lpt.modules.TrajectoryGenerator`) and a mask; not under ``torch.compile``.
            Default True.
        check_inputs (bool): validate shapes, keys and finiteness (host syncs). Default True. Under
            ``torch.compile`` the value checks (finite returns, right-padded masks) are skipped: they
            are data-dependent; shapes and dtypes are still checked.

    The output also holds detached diagnostics: ``energy_before`` / ``energy_after`` (mean
    ``-log p(z0 | tau, y)`` at the chains' start and at the sampled ``z0``), ``return_error`` and the
    sampled ``z0``. ``energy_after`` costs one more forward of the three modules per step (~8-10 % of a
    training step): ``loss.select_out_keys(...)`` without it skips that evaluation, as
    :class:`~torchrl_lpt.train.TrainingRun` does.

    ``torch.compile(loss)`` traces no data-dependent Python: with persistent chains in the batch
    the compiled sampler runs ``max(langevin_steps, langevin_steps_persistent)`` steps (the chains
    that need fewer are masked, the same ``z0``) instead of the eager loss's host-synced
    ``max`` over the batch, and the parameters are not frozen while sampling (only memory).
    Dynamo still breaks the graph at the sampler's ``torch.autograd.grad`` (unless
    ``torch._dynamo.config.trace_autograd_ops``); ``benchmarks/bench_compile.py`` measures whether
    compiling pays (docs/performance.md).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_lpt.modules import make_prior, make_trajectory_generator, make_return_head
        >>> from torchrl_lpt import LPTLoss
        >>> latent = (4, 16)
        >>> loss = LPTLoss(make_prior(latent), make_trajectory_generator(3, 2, latent_shape=latent,
        ...     context_length=8, n_layers=2, hidden=32), make_return_head(latent))
        >>> B, T = 4, 20
        >>> td = TensorDict({"observation": torch.randn(B, T, 3), "action": torch.randn(B, T, 2),
        ...     "return": torch.randn(B), "mask": torch.ones(B, T, dtype=torch.bool)}, [B])
        >>> out = loss(td)
        >>> (out["loss_action"] + out["loss_return"]).backward()
        >>> out["z0"].shape
        torch.Size([4, 4, 16])
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys read and written by the loss (change them with ``loss.set_keys(...)``).

        Attributes:
            observation: ``[B, T, obs_dim]``. Defaults to ``"observation"``.
            action: ``[B, T, action_dim]`` (one-hot for discrete). Defaults to ``"action"``.
            action_mask: ``[B, T, n]`` legal discrete actions, optional. Defaults to ``"action_mask"``.
            return_: final return ``y``, ``[B]``. Defaults to ``"return"``.
            mask: ``[B, T]`` True on valid steps, optional. Defaults to ``"mask"``.
            traj_index: ``[B]`` trajectory id, passed through to the output. Defaults to ``"traj_index"``.
            chain: persistent chain ``[B, *latent_shape]``, optional. Defaults to ``"z0_chain"``.
            chain_valid: ``[B]`` bool, whether ``chain`` holds a state. Defaults to ``"z0_chain_valid"``.
            z0: output key of the sampled ``z0``. Defaults to ``"z0"``.
            action_pred: the generator's output read by the loss. Defaults to ``"action_pred"``.
            return_pred: the return head's output read by the loss. Defaults to ``"return_pred"``.
        """

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        action_mask: NestedKey = "action_mask"
        return_: NestedKey = "return"
        mask: NestedKey = "mask"
        traj_index: NestedKey = "traj_index"
        chain: NestedKey = "z0_chain"
        chain_valid: NestedKey = "z0_chain_valid"
        z0: NestedKey = "z0"
        action_pred: NestedKey = "action_pred"
        return_pred: NestedKey = "return_pred"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(
        self,
        prior: TensorDictModule,
        trajectory_generator: TensorDictModule,
        return_head: TensorDictModule,
        *,
        langevin_steps: int = 15,
        langevin_steps_persistent: int = 2,
        langevin_step_size: float = OFFICIAL_LANGEVIN_STEP,
        langevin_noise: bool = True,
        langevin_grad_clip: float | None = None,
        return_weight: float = 0.25,
        reduction: str | None = None,
        check_inputs: bool = True,
        langevin_chunk: int | None = None,
        bucket_by_length: bool = True,
    ):
        super().__init__()
        # references to parts of the modules, not registered again (the state_dict stays the modules')
        object.__setattr__(self, "action_likelihood", find_part(
            trajectory_generator, "step_log_prob", "trajectory_generator",
            "the action log_prob: step_log_prob(action_pred, action, mask, action_mask)"))
        object.__setattr__(self, "return_likelihood", find_part(
            return_head, "prediction_log_prob", "return_head", "the return log_prob: prediction_log_prob(return_pred, y)"))
        self.prior = prior
        self.trajectory_generator = trajectory_generator
        self.return_head = return_head
        self._z0_key = single_in_key(prior, "prior")
        self._latent_key = latent_key(prior, trajectory_generator, "trajectory_generator")
        latent_key(prior, return_head, "return_head")
        self.latent_shape = tuple(self.action_likelihood.latent_shape)
        if langevin_steps < 1 or langevin_steps_persistent < 0:
            raise ValueError(
                f"langevin_steps must be >= 1 and langevin_steps_persistent >= 0, "
                f"got {langevin_steps}, {langevin_steps_persistent}"
            )
        if langevin_chunk is not None and (isinstance(langevin_chunk, bool) or not isinstance(langevin_chunk, int)
                                           or langevin_chunk < 1):
            raise ValueError(f"langevin_chunk must be None or an int >= 1 (trajectories per chunk), got {langevin_chunk!r}")
        self.langevin_chunk = langevin_chunk
        if not isinstance(bucket_by_length, bool):
            raise ValueError(f"bucket_by_length must be True or False, got {bucket_by_length!r}")
        self.bucket_by_length = bucket_by_length
        reduction = "mean" if reduction is None else reduction
        if reduction not in REDUCTIONS:
            raise ValueError(f"reduction must be one of {REDUCTIONS}, got {reduction!r}")
        self.reduction = reduction
        self.langevin_steps = langevin_steps
        self.langevin_steps_persistent = langevin_steps_persistent
        self.langevin_step_size = langevin_step_size
        self.langevin_noise = langevin_noise
        self.langevin_grad_clip = langevin_grad_clip
        self.return_weight = return_weight
        self.check_inputs = check_inputs

    @property
    def _generator(self):
        """The generator's likelihood part (backward-compatible name)."""
        return self.action_likelihood

    @property
    def _return_head(self):
        return self.return_likelihood

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        k = self.tensor_keys
        return [k.observation, k.action, k.return_, k.mask, k.traj_index, k.chain, k.chain_valid, k.action_mask]

    @property
    def out_keys(self):
        if "_out_keys_apparent" in self.__dict__:  # select_out_keys
            return self.__dict__["_out_keys_apparent"]
        return ["loss_action", "loss_return", "energy_before", "energy_after", "return_error", self.tensor_keys.z0,
                self.tensor_keys.traj_index]

    @out_keys.setter
    def out_keys(self, value):
        self.__dict__["_out_keys_apparent"] = list(value)

    def reset_out_keys(self):
        super().reset_out_keys()
        self.__dict__.pop("_out_keys_apparent", None)
        return self

    def select_out_keys(self, *out_keys) -> "LPTLoss":
        """Keep only ``out_keys`` in the output (TorchRL's ``select_out_keys``), and the sampled ``z0``
        (``tensor_keys.z0``) whatever is selected: :meth:`write_back_chains` stores it into the persistent
        chains, so a selection without it would break the next step's chain start."""
        keys = list(out_keys)
        if self.tensor_keys.z0 not in keys:
            keys.append(self.tensor_keys.z0)
        return super().select_out_keys(*keys)

    @property
    def functional(self) -> bool:
        """False: the loss calls its modules with their own parameters (no ``*_params`` copies), so
        ``get_stateful_net(name)`` is the module itself; ``TensorDict.from_module(loss)`` /
        ``params.to_module(loss)`` swap all of them at once (``torch.func`` style)."""
        return False

    # ------------------------------------------------------------------
    def _z(self, z0: torch.Tensor) -> torch.Tensor:
        """``U_alpha(z0)`` through the prior's keys."""
        td = self.prior(TensorDict({self._z0_key: z0}, batch_size=z0.shape[:1]))
        return td.get(self._latent_key)

    def _dtype(self) -> torch.dtype:
        return next((p.dtype for p in self.parameters()), torch.get_default_dtype())

    def _modules_td(self, td: TensorDictBase) -> TensorDictBase:
        """The entries the generator and return head read, under their in-keys (see the class docstring)."""
        k, default = self.tensor_keys, self.default_keys()
        alias = {getattr(default, f): getattr(k, f) for f in ("observation", "action", "action_mask")}
        produced = set(self.prior.out_keys) | {self._z0_key}
        out = TensorDict({}, batch_size=td.batch_size[:1], device=td.device)
        present = set(td.keys(True))
        for role, module in (("trajectory_generator", self.trajectory_generator), ("return_head", self.return_head)):
            for key in module.in_keys:
                if key in produced or key in out.keys(True):
                    continue
                source = key if key in present else alias.get(key)
                if source is None or source not in present:
                    raise KeyError(f"LPTLoss: the {role} reads {key!r}, which the batch lacks (its entries: "
                                   f"{sorted(map(str, td.keys(True, True)))}); build the module with in_keys that "
                                   "name the batch's keys")
                out.set(key, td.get(source))
        return out

    def _read(self, td: TensorDictBase) -> _Batch:
        k = self.tensor_keys
        present = set(td.keys(True))
        missing = [key for key in (k.observation, k.action, k.return_) if key not in present]
        if missing:
            raise KeyError(
                f"LPTLoss: input tensordict lacks {missing}; it has {sorted(map(str, present))}. "
                "Remap names with loss.set_keys(observation=..., action=..., return_=...)."
            )
        obs, action, y = td.get(k.observation), td.get(k.action), td.get(k.return_)
        # (dynamo cannot trace the inference-mode queries; a compiled call checks nothing here)
        if not _compiling() and (torch.is_inference_mode_enabled() or obs.is_inference()):
            where = "called under torch.inference_mode()" if torch.is_inference_mode_enabled() else \
                "given tensors made under torch.inference_mode()"
            raise RuntimeError(
                f"LPTLoss: {where}. The posterior z0 ~ p(z0 | tau, y) is sampled by Langevin dynamics, which "
                "needs gradients with respect to z0: call the loss outside inference_mode (torch.no_grad() "
                "is fine, the sampler enables gradients itself), on tensors made outside it (or .clone()d)."
            )
        mask = td.get(k.mask, None)
        action_mask = td.get(k.action_mask, None)
        if y.ndim == 2 and y.shape[-1] == 1:
            y = y.squeeze(-1)
        if self.check_inputs:
            B = obs.shape[0]
            dtype = self._dtype()
            for key, value in ((k.observation, obs), (k.action, action)):
                if value.is_floating_point() and value.dtype != dtype:
                    raise TypeError(f"LPTLoss: {key!r} is {value.dtype} but the modules are {dtype}; cast the batch "
                                    f"(batch.to({dtype})) or the loss (loss.to({value.dtype}))")
            if y.shape != (B,):
                raise ValueError(f"LPTLoss: {k.return_!r} must be [B={B}] (one return per trajectory), got {tuple(y.shape)}")
            # the checks of values are host syncs (graph breaks): a compiled call checks shapes and dtypes only
            values = not _compiling()
            if values and not torch.isfinite(y).all():
                raise ValueError(f"LPTLoss: {k.return_!r} contains NaN/inf at rows {(~torch.isfinite(y)).nonzero().flatten().tolist()}")
            if mask is not None and mask.shape != obs.shape[:2]:
                raise ValueError(f"LPTLoss: {k.mask!r} must be [B, T]={tuple(obs.shape[:2])}, got {tuple(mask.shape)}")
            if values and mask is not None:
                _check_right_padded(mask.bool(), k.mask)
            check = getattr(self.action_likelihood, "validate_inputs", None)
            if check is not None and type(self.trajectory_generator) is TensorDictModule:
                check(obs, action)  # raw data goes straight into the generator: its shapes must fit
        if mask is not None:
            mask = mask.bool()
            n_valid = mask.sum().clamp_min(1)
        else:
            n_valid = torch.tensor(obs.shape[0] * obs.shape[1], device=obs.device)
        return _Batch(self._modules_td(td), action, y.to(self._dtype()), mask, action_mask, n_valid)

    def _initial_chains(self, td: TensorDictBase, B: int, device):
        """Warm start from stored chains where valid; noise elsewhere. Returns (z_init, n_steps per sample)."""
        k = self.tensor_keys
        noise = torch.randn((B, *self.latent_shape), device=device, dtype=self._dtype())
        chain = td.get(k.chain, None)
        if chain is None:
            return noise, None
        valid = td.get(k.chain_valid, None)
        valid = torch.ones(B, dtype=torch.bool, device=device) if valid is None else valid.bool().reshape(B)
        if self.check_inputs and chain.shape != (B, *self.latent_shape):
            raise ValueError(f"LPTLoss: {k.chain!r} must be [B, *latent_shape]={(B, *self.latent_shape)}, got {tuple(chain.shape)}")
        view = (B,) + (1,) * len(self.latent_shape)
        z_init = torch.where(valid.view(view), chain.to(device=device, dtype=noise.dtype), noise)
        steps = torch.where(valid, self.langevin_steps_persistent, self.langevin_steps)
        return z_init, steps

    # -- the modules, by keys ------------------------------------------------
    def _action_log_prob(self, batch: _Batch, z0: torch.Tensor) -> torch.Tensor:
        """``sum_t log p_beta(a_t | ..., U(z0))`` ``[B]``: prior and generator run on ``batch.modules_td``."""
        td = batch.modules_td
        td.set(self._z0_key, z0)
        self.trajectory_generator(self.prior(td))
        pred = self._get_output(td, self.tensor_keys.action_pred, self.trajectory_generator, "trajectory_generator")
        return self.action_likelihood.step_log_prob(pred, batch.action, batch.mask, batch.action_mask).sum(-1)

    def _return_log_prob(self, batch: _Batch, z0: torch.Tensor | None = None):
        """``(log p_gamma(y | z), return_pred)``, each ``[B]``; ``z0=None``: the latent already in ``modules_td``."""
        td = batch.modules_td
        if z0 is not None:
            td.set(self._z0_key, z0)
            self.prior(td)
        self.return_head(td)
        pred = self._get_output(td, self.tensor_keys.return_pred, self.return_head, "return_head")
        if pred.ndim == 2 and pred.shape[-1] == 1:
            pred = pred.squeeze(-1)
        return self.return_likelihood.prediction_log_prob(pred, batch.y), pred

    @staticmethod
    def _get_output(td, key, module, role):
        value = td.get(key, None)
        if value is None:
            raise KeyError(f"LPTLoss: {role} wrote no {key!r} (its out_keys are {list(module.out_keys)}); "
                           f"set the loss key: loss.set_keys({'action_pred' if role.startswith('traj') else 'return_pred'}=...)")
        return value

    def _fast_generator(self) -> bool:
        """The documented generator: a ``TensorDictModule`` reading ``(observation, action, latent)`` whose module
        has ``log_prob_fn`` (the sampler's fast path; what :meth:`_groups` may crop)."""
        gen = self.trajectory_generator
        return type(gen) is TensorDictModule and hasattr(gen.module, "log_prob_fn") and len(gen.in_keys) == 3 \
            and gen.in_keys[2] == self._latent_key

    def _groups(self, batch: _Batch) -> list[tuple[torch.Tensor, _Batch]] | None:
        """``[(row index, the rows' batch cut to their longest)]`` (``bucket_by_length``), or None: the batch
        as it is (no mask, no padding to save, another generator, or compiling)."""
        if not self.bucket_by_length or batch.mask is None or _compiling() or not self._fast_generator():
            return None
        lengths = batch.mask.sum(1).tolist()  # one host sync
        T = batch.mask.shape[1]
        device = batch.mask.device
        overhead = GROUP_OVERHEAD_STEPS.get(device.type, _OTHER_DEVICE_OVERHEAD_STEPS)
        groups = length_groups(lengths, overhead)
        if len(groups) == 1 and groups[0][1] == T:
            return None
        step_keys = self.trajectory_generator.in_keys[:2]
        out = []
        for rows, length in groups:
            index = torch.tensor(rows, device=device)
            td = batch.modules_td[index]
            for key in step_keys:
                td.set(key, td.get(key)[:, :length])
            cut = (lambda x: None if x is None else x[index, :length])
            out.append((index, _Batch(td, cut(batch.action), batch.y[index], cut(batch.mask), cut(batch.action_mask),
                                      batch.n_valid)))
        return out

    def _target(self, batch: _Batch):
        """The sampler's target ``z0 -> log p(z0 | tau, y)`` ``[B]`` (up to a constant)."""
        gen = self.trajectory_generator
        if self._fast_generator():
            # the documented fast path: the generator computes its z-independent part once
            td = batch.modules_td
            trajectory_log_prob = gen.module.log_prob_fn(td.get(gen.in_keys[0]), td.get(gen.in_keys[1]),
                                                         batch.mask, batch.action_mask)

            def log_prob(z0: torch.Tensor) -> torch.Tensor:
                td.set(self._z0_key, z0)
                self.prior(td)
                return (standard_normal_log_prob(z0) + self._return_log_prob(batch)[0]
                        + trajectory_log_prob(td.get(self._latent_key)))

            return log_prob

        def log_prob(z0: torch.Tensor) -> torch.Tensor:
            lp_action = self._action_log_prob(batch, z0)  # runs the prior: the latent is in modules_td
            return standard_normal_log_prob(z0) + self._return_log_prob(batch)[0] + lp_action

        return log_prob

    def log_posterior(self, tensordict: TensorDictBase):
        """The sampler's target ``z0 -> log p(z0 | tau, y)`` (up to a constant), ``[B]``, for this batch (with
        ``bucket_by_length``, a :class:`~torchrl_lpt.langevin.RowChunks` over the length groups)."""
        batch = self._read(tensordict)
        groups = self._groups(batch)
        if groups is None:
            return self._target(batch)
        return RowChunks([(index, self._target(part)) for index, part in groups])

    def sample_posterior(self, tensordict: TensorDictBase, *, energy_after: bool = True, _batch: _Batch | None = None,
                         _groups: list | None | bool = False):
        """Langevin ``z0 ~ p(z0 | tau, y)`` from the batch's chains (or noise). Returns a :class:`LangevinResult`;
        ``energy_after=False`` skips the evaluation at the result (``log_prob_final`` is then None): one
        forward of the three modules less.

        The modules run in eval mode while sampling (no dropout), so the target is
        the model's posterior rather than a randomly perturbed one, and their
        parameters are frozen (``requires_grad`` off, restored after): the sampler
        needs gradients for ``z0`` only, and autograd then keeps no tensors for
        parameter gradients.
        """
        batch = self._read(tensordict) if _batch is None else _batch
        groups = self._groups(batch) if _groups is False else _groups
        B = batch.action.shape[0]
        z_init, steps = self._initial_chains(tensordict, B, batch.action.device)
        modules = (self.prior, self.trajectory_generator, self.return_head)
        if steps is None:
            n_steps = self.langevin_steps
        elif _compiling():
            # no data-dependent loop length in a compiled graph: run the longest, the chains that need
            # fewer steps are masked (steps_per_sample) and do not move after theirs (the same z0)
            n_steps = max(self.langevin_steps, self.langevin_steps_persistent)
        else:
            n_steps = int(steps.max())  # a host sync: fewer steps when every chain of the batch is warm
        # freezing the parameters only spares autograd their saved tensors (the sampler differentiates
        # with respect to z0 alone); dynamo cannot trace requires_grad_ on parameters: not compiled
        frozen = contextlib.nullcontext() if _compiling() else frozen_parameters(*modules)
        chunk = self.langevin_chunk
        # the rows in groups (bucket_by_length), one RowChunks part per group (and per chunk of it), indexed by
        # the group's rows: RowChunks puts the values and gradients back in the batch's order
        if groups is None:
            groups = [(slice(0, B), batch)]
        with eval_mode(*modules), frozen:
            if len(groups) == 1 and isinstance(groups[0][0], slice) and (chunk is None or chunk >= B):
                target = self._target(batch)
            else:  # one part's graph at a time
                step = B if chunk is None else chunk
                target = RowChunks([(slice(i, i + step) if isinstance(index, slice) else index[i:i + step],
                                     self._target(_rows(part, slice(i, i + step))))
                                    for index, part in groups for i in range(0, part.action.shape[0], step)])
            return langevin_sample(
                target,
                z_init,
                n_steps=n_steps,
                step_size=self.langevin_step_size,
                noise=self.langevin_noise,
                grad_clip=self.langevin_grad_clip,
                steps_per_sample=steps,
                final_log_prob=energy_after,
            )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = self._read(tensordict)
        # the energy at the sampled z0 costs a forward of its own: only when it is selected (select_out_keys)
        energy_after = "energy_after" in self.out_keys
        groups = self._groups(batch)
        sample = self.sample_posterior(tensordict, energy_after=energy_after, _batch=batch, _groups=groups)
        z0 = sample.z0  # detached: Algorithm 1 takes the MLE step at the sampled z0

        if groups is None:
            lp_action = self._action_log_prob(batch, z0)  # [B]
            lp_return, return_pred = self._return_log_prob(batch)  # [B]; the latent of z0 is in modules_td
        else:  # each group of rows cut to its longest (bucket_by_length), back in the batch's order
            inv = torch.argsort(torch.cat([index for index, _ in groups]))
            lp_action = torch.cat([self._action_log_prob(part, z0[index]) for index, part in groups])[inv]
            lp_return, return_pred = self._return_log_prob(batch, z0)
        B = lp_action.shape[0]
        return_error = (return_pred.detach() - batch.y).abs()
        energies = {"energy_before": -sample.log_prob_init}
        if energy_after:
            energies["energy_after"] = -sample.log_prob_final
        if self.reduction == "none":
            terms = {"loss_action": -lp_action * (B / batch.n_valid), "loss_return": -self.return_weight * lp_return,
                     **energies, "return_error": return_error}
            batch_size = [B]
        else:
            scale = B if self.reduction == "sum" else 1
            terms = {"loss_action": -lp_action.sum() * (scale / batch.n_valid),
                     "loss_return": -self.return_weight * (lp_return.sum() if scale != 1 else lp_return.mean()),
                     **{k: v.mean() for k, v in energies.items()}, "return_error": return_error.mean()}
            batch_size = []
        out = TensorDict({**terms, self.tensor_keys.z0: z0}, batch_size=batch_size)
        traj_index = tensordict.get(self.tensor_keys.traj_index, None)
        if traj_index is not None:
            out.set(self.tensor_keys.traj_index, traj_index)
        return out

    # -- the modules at a given latent (diagnostics, plots) ---------------------
    def latent(self, z0: torch.Tensor) -> torch.Tensor:
        """``z = U_alpha(z0)`` ``[B, *latent_shape]``, through the prior's keys."""
        return self._z(z0)

    def action_log_prob_steps(self, tensordict: TensorDictBase, z: torch.Tensor,
                              mask: torch.Tensor | None = None) -> torch.Tensor:
        """``log p_beta(a_t | ..., z)`` per step ``[B, T]`` of the batch at the latent ``z`` (0 off ``mask``).

        ``mask`` defaults to the batch's; constants of the likelihood are dropped.
        """
        batch = self._read(tensordict)
        mask = batch.mask if mask is None else mask
        groups = self._groups(batch)
        if groups is not None:  # each group cut to its longest (bucket_by_length), then padded back with 0
            out = None
            for index, part in groups:
                lp = self._step_log_prob(part, z[index], mask[index, :part.action.shape[1]])
                if out is None:
                    out = lp.new_zeros(mask.shape)
                out[index, :lp.shape[1]] = lp
            return out
        return self._step_log_prob(batch, z, mask)

    def _step_log_prob(self, batch: _Batch, z: torch.Tensor, mask) -> torch.Tensor:
        td = batch.modules_td
        td.set(self._latent_key, z)
        self.trajectory_generator(td)
        pred = self._get_output(td, self.tensor_keys.action_pred, self.trajectory_generator, "trajectory_generator")
        return self.action_likelihood.step_log_prob(pred, batch.action, mask, batch.action_mask)

    def predict_return(self, z: torch.Tensor) -> torch.Tensor:
        """The return head's prediction ``r_gamma(z)`` ``[B]`` (data units), through its keys."""
        td = self.return_head(TensorDict({self._latent_key: z}, batch_size=z.shape[:1]))
        pred = self._get_output(td, self.tensor_keys.return_pred, self.return_head, "return_head")
        return pred.squeeze(-1) if pred.ndim == 2 and pred.shape[-1] == 1 else pred

    # -- persistent chains ----------------------------------------------------
    def write_back_chains(self, replay_buffer, sample: TensorDictBase, out: TensorDictBase | torch.Tensor, *,
                          index_key: NestedKey = "index") -> None:
        """Store this loss's sampled ``z0`` into the chain columns of the rows ``sample`` came from.

        The keys are the loss's: ``z0`` is read from ``out`` under ``tensor_keys.z0`` and
        written to ``tensor_keys.chain`` / ``tensor_keys.chain_valid`` (nested keys fine).
        See :func:`torchrl_lpt.write_back_chains`.
        """
        from .chains import write_back_chains

        k = self.tensor_keys
        write_back_chains(replay_buffer, sample, out, index_key=index_key, chain_key=k.chain, valid_key=k.chain_valid,
                          z0_key=k.z0)
