"""``LPTActor``: plan ``z`` once per episode (Algorithm 2), then act with a rolling window of ``K`` steps."""
from __future__ import annotations

import dataclasses
import itertools
import secrets

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite, OneHot, Unbounded
from torchrl.envs.utils import ExplorationType, exploration_type

from .langevin import OFFICIAL_LANGEVIN_STEP, PLAN_LANGEVIN_STEPS, eval_mode, infer_plan
from .modules.cache import TrajectoryKVCache
from .modules.wiring import latent_key, single_in_key
from .planning import PlanBank, PlanStart, check_target, draw_starts
from .rolling import RollingWindow, discrete_action, with_newest, window_timesteps

__all__ = ["LPTActor"]

EPISODE_KEY = "lpt_episode"  # which episode an env is in: the actor's KV cache holds a row for known ones
STATE_KEYS = ("lpt_z0", "lpt_z", "lpt_obs", "lpt_action", "lpt_step", EPISODE_KEY)


class LPTActor(TensorDictModuleBase):
    """Plans a latent ``z ~ p(z0 | y)^w`` at each episode start and acts with ``p_beta``.

    **State in the rollout.** Per-env state travels in the tensordict (as recurrent states do in
    TorchRL), read at the root and written under ``"next"`` (:attr:`state_keys`, specs in
    :meth:`state_specs`):

    * ``lpt_z0`` / ``lpt_z`` ``[*latent_shape]``: the plan ``z0`` and its latent ``z = U(z0)``,
      made at the episode start and carried unchanged to its end (or to a replan);
    * ``lpt_obs`` ``[K - 1, obs_dim]`` / ``lpt_action`` ``[K - 1, action_dim]``: the last ``K - 1``
      generator inputs, oldest first (with an observation encoder in front of the generator,
      the encoded observations);
    * ``lpt_step`` ``[1]`` int64: steps taken in the episode (the window's valid length and the
      generator's timestep);
    * ``lpt_episode`` ``[1]`` int64: which episode the actor's cache row holds (the KV cache itself
      stays in the actor).

    Add :meth:`make_tensordict_primer` and ``InitTracker()`` to the env: an env whose
    ``is_init`` is True is (re)planned and its window cleared, the others keep theirs.
    Because the generator's receptive field is exactly ``K`` steps, acting from
    this window reproduces the training-time predictions exactly. :attr:`spec` is the
    ``Composite`` of what the actor writes (the action, bounded as the generator's, and the
    next state), as TorchRL actors expose.

    **Target return.** ``y`` is read, per env, from the tensordict's ``target_return``
    key when it is there (TorchRL's ``TargetReturn`` transform writes it; the value at the
    episode start is the one planned for), else ``target_return`` / :meth:`set_target_return`.
    An env whose ``lpt_replan`` entry (bool, optional) is True gets a new plan for its
    current target and keeps its window and step counter (``is_init`` replans and clears
    them); with the actor-held KV cache it is acted from its window for the rest of the
    episode (the cached keys/values were computed under the old plan).

    **Modes.** The actor always acts with the modules in eval mode (no dropout), whatever
    mode they are in (they share parameters with the loss, which trains them in train
    mode), and restores their mode after. Actions are the mean (continuous) / argmax
    (discrete) unless sampling is asked for: ``sample=True``, or ``sample=None`` (default)
    under ``set_exploration_type(ExplorationType.RANDOM)`` -- as TorchRL's
    ``ProbabilisticActor``, so a ``Collector`` (which sets ``RANDOM`` unless given
    ``exploration_type=``) samples, and ``DETERMINISTIC`` / ``MODE`` / ``MEAN`` or no
    exploration type at all (``env.rollout``) give the mean. Planning always runs its
    Langevin chain (noise included): that is inference, not exploration.

    **KV cache.** With ``kv_cache=True`` (the default) the actor keeps every layer's keys
    and values of the last tokens (:class:`~torchrl_lpt.modules.cache.TrajectoryKVCache`)
    and the cross-attention keys/values of the plan, and pushes only the two new tokens
    ``a_{t-1}, s_t`` through the network each step instead of recomputing the ``K``-step
    window: the same actions (to float rounding) at a fraction of the cost. It reproduces
    the training-time predictions also when ``attention_window`` gives a receptive field
    longer than ``K`` (where the window recompute truncates at ``K`` steps). The cache is
    ``n_layers * 2 * (2 max_l w_l - 1) * hidden`` floats per env; it stays inside the
    actor, one row per env of the batch it is called on, so that ``env.rollout`` and
    collectors do not store it at every step (87 MB for 4 envs x 300 steps of the hopper
    model). An env whose episode (``lpt_episode``) and step the actor does not hold (a
    state made by hand, another batch of envs in between, a tensordict acted on twice, a
    replan) is acted from its window instead, exactly as ``kv_cache=False``, until its
    next episode; one actor acting several env batches in turn thus acts them all from
    their windows: give each batch its own actor (they may share the modules) to keep the
    cache.

    **The generator the loss takes.** Acting needs the generator's incremental interface (the
    KV cache, or a window with absolute timesteps), which keys cannot carry: the
    generator is a ``TensorDictModule`` around a :class:`~torchrl_lpt.modules.TrajectoryGenerator`,
    or -- as :class:`~torchrl_lpt.LPTLoss` takes it -- a ``TensorDictSequential`` whose last
    module is one, the modules in front (an observation encoder, a normalisation) being
    per-step maps of the env's entries: the actor runs them on each step's tensordict and
    acts on what the generator reads (its first in-key, written to the tensordict too). As
    in the loss, a front module's in-key ``"observation"`` / ``"action_mask"`` that the
    tensordict lacks reads the remapped key (``set_keys(observation=...)``). The return
    head is called by keys (any ``TensorDictModuleBase``, see
    :func:`~torchrl_lpt.langevin.plan_log_prob`).

    Args:
        prior: ``TensorDictModule`` ``z0 -> z``.
        trajectory_generator: ``TensorDictModule`` wrapping a :class:`~torchrl_lpt.modules.TrajectoryGenerator`,
            or a ``TensorDictSequential`` ending with one (see above).
        return_head: ``z -> return_pred`` by keys, e.g. :func:`~torchrl_lpt.modules.make_return_head`.

    Keyword Args:
        target_return: desired return ``y`` (data units), scalar or one per env; used where the
            tensordict has no ``target_return`` key.
        guidance_weight: ``w`` (1 = LPT, > 1 = LPT-EI).
        langevin_steps, langevin_step_size, langevin_noise: the planning sampler's ``N``, ``s``
            (defaults: 20 steps of 0.045, the official code's; see :mod:`torchrl_lpt.langevin`).
        plan_init, init_chain, plan_bank, plan_bank_k, plan_bank_start_k: where each plan's chain starts, as
            :class:`~torchrl_lpt.planning.PlanStart` (``init``, ``chain``, ``bank``, ``k``, ``start_k``) reads
            them: ``"noise"`` (the paper), ``"chain"`` (every plan from ``init_chain`` ``[*latent_shape]``, e.g.
            the best training trajectory's stored chain, as the official code does) or ``"posteriors"`` (each
            plan from a row of ``plan_bank``, a :class:`~torchrl_lpt.planning.PlanBank`, drawn among the
            ``plan_bank_k`` (default 16) whose returns are nearest its target; with ``plan_bank_start_k = N >=
            1``, among the ``N`` of those whose first observation is nearest the observation the env plans from
            -- the episode's first, the current one on a replan -- in the generator's normalised units:
            :func:`~torchrl_lpt.planning.draw_starts`). ``plan_init=None`` (default): ``"chain"`` with
            ``init_chain``, ``"posteriors"`` with ``plan_bank``, else ``"noise"``. With ``langevin_steps=0``
            the start is the plan.
        plan_start: the same as one :class:`~torchrl_lpt.planning.PlanStart` (e.g.
            ``PlanStart.from_config(cfg, ...)``), instead of the five above.
        sample: True: sample actions (Gaussian with the generator's ``action_std`` /
            categorical); False: the mean / argmax; None (default): follow the exploration type.
        kv_cache: act incrementally from a per-env key/value cache (see above). Default True.
        kv_cache_in_rollout: removed (0.1.0): the cache is always held by the actor; passing it raises.
        observation_key, action_key, action_mask_key, target_return_key, is_init_key, replan_key: env
            keys (nested keys fine; also :meth:`set_keys`, :attr:`tensor_keys`).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_lpt import LPTActor
        >>> from torchrl_lpt.modules import make_prior, make_return_head, make_trajectory_generator
        >>> latent = (2, 8)
        >>> actor = LPTActor(make_prior(latent, "mlp", hidden=8), make_trajectory_generator(3, 1,
        ...     latent_shape=latent, context_length=4, hidden=16, n_layers=1, n_heads=1, max_timestep=32),
        ...     make_return_head(latent), target_return=1.0, langevin_steps=2)
        >>> actor.set_keys(observation=("agent", "obs"))  # doctest: +ELLIPSIS
        LPTActor(...)
        >>> td = TensorDict({("agent", "obs"): torch.randn(2, 3), "is_init": torch.ones(2, 1, dtype=torch.bool)}, [2])
        >>> td = actor(td)
        >>> td["action"].shape, td["next", "lpt_step"].view(-1).tolist()
        (torch.Size([2, 1]), [1, 1])
    """

    @dataclasses.dataclass
    class _AcceptedKeys:
        """Env keys read and written by the actor (change them with ``actor.set_keys(...)``).

        Attributes:
            observation: the env's observation ``[N, obs_dim]`` (with modules in front of the
                generator: what they read as ``"observation"``). Defaults to ``"observation"``.
            action: where the action ``[N, action_dim]`` is written (one-hot for discrete). Defaults to ``"action"``.
            action_mask: ``[N, n]`` legal discrete actions, optional. Defaults to ``"action_mask"``.
            target_return: per-env ``y`` (TorchRL's ``TargetReturn``), optional. Defaults to ``"target_return"``.
            is_init: ``[N, 1]`` bool, True at an episode start (``InitTracker``). Defaults to ``"is_init"``.
            replan: ``[N]`` bool, optional: a new plan, same episode. Defaults to ``"lpt_replan"``.
        """

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        action_mask: NestedKey = "action_mask"
        target_return: NestedKey = "target_return"
        is_init: NestedKey = "is_init"
        replan: NestedKey = "lpt_replan"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(
        self,
        prior: TensorDictModule,
        trajectory_generator: TensorDictModule,
        return_head: TensorDictModuleBase,
        *,
        target_return: float | torch.Tensor,
        guidance_weight: float = 1.0,
        langevin_steps: int = PLAN_LANGEVIN_STEPS,
        langevin_step_size: float = OFFICIAL_LANGEVIN_STEP,
        langevin_noise: bool = True,
        plan_init: str | None = None,
        init_chain: torch.Tensor | None = None,
        plan_bank: PlanBank | None = None,
        plan_bank_k: int | None = None,
        plan_bank_start_k: int = 0,
        plan_start: PlanStart | None = None,
        sample: bool | None = None,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        action_mask_key: NestedKey = "action_mask",
        target_return_key: NestedKey = "target_return",
        is_init_key: NestedKey = "is_init",
        replan_key: NestedKey = "lpt_replan",
        kv_cache: bool = True,
        kv_cache_in_rollout: bool | None = None,
    ):
        super().__init__()
        if kv_cache_in_rollout is not None:
            raise TypeError("LPTActor: kv_cache_in_rollout was removed in 0.1.0: the KV cache is held by the actor "
                            "and never travels in the tensordict (lpt_kv / lpt_zkv are gone); to act several env "
                            "batches in turn with the cache, give each batch its own LPTActor (they may share the "
                            "modules)")
        self._front = _split_generator(trajectory_generator)
        self.prior, self.trajectory_generator, self.return_head = prior, trajectory_generator, return_head
        self._z0_key = single_in_key(prior, "prior")
        self._latent_key = latent_key(prior, trajectory_generator, "trajectory_generator")
        gen = self.generator
        self.latent_shape = tuple(gen.latent_shape)
        if plan_start is None:
            plan_start = PlanStart(plan_init, init_chain, plan_bank, plan_bank_k, plan_bank_start_k)
        elif any(v is not None for v in (plan_init, init_chain, plan_bank, plan_bank_k)) or plan_bank_start_k:
            raise ValueError("LPTActor: give plan_start or plan_init / init_chain / plan_bank / plan_bank_k / "
                             "plan_bank_start_k, not both")
        self.plan_start = plan_start.fits(self.latent_shape, gen.obs_dim)  # where plans start: draw_starts
        self.set_target_return(target_return)
        self.guidance_weight = guidance_weight
        self.langevin_steps, self.langevin_step_size, self.langevin_noise = langevin_steps, langevin_step_size, langevin_noise
        if sample not in (None, True, False):
            raise ValueError(f"sample must be True, False or None (follow the exploration type), got {sample!r}")
        self.sample = sample
        self.window = gen.context_length - 1  # past steps kept besides the current one
        # the cache reads a_{t-1} from the window; with K = 1 there is none to read, which only
        # matters when a longer receptive field would still see it
        self.kv_cache = TrajectoryKVCache(gen) if kv_cache and (self.window or gen.receptive_field == 1) else None
        self.state_keys = STATE_KEYS
        self._window = RollingWindow("LPTActor", self.state_specs(), windows=("lpt_obs", "lpt_action"), step="lpt_step")
        self._rows = None  # the actor-held KV cache: (kv [N, ...], zkv [N, ...], episode id [N], its step [N])
        self._episodes = itertools.count(secrets.randbits(40) << 20)  # ids unlikely to clash across actors
        self.tensor_keys = self._AcceptedKeys(
            observation=observation_key, action=action_key, action_mask=action_mask_key,
            target_return=target_return_key, is_init=is_init_key, replan=replan_key)
        self._set_io_keys()

    # -- keys ------------------------------------------------------------------
    def set_keys(self, **keys: NestedKey) -> "LPTActor":
        """Rename env keys (:class:`_AcceptedKeys`): ``observation``, ``action``, ``action_mask``,
        ``target_return``, ``is_init``, ``replan``; as ``LossModule.set_keys``."""
        accepted = [f.name for f in dataclasses.fields(self._AcceptedKeys)]
        unknown = sorted(set(keys) - set(accepted))
        if unknown:
            raise ValueError(f"LPTActor.set_keys: unknown {unknown}; accepted: {accepted}")
        self.tensor_keys = dataclasses.replace(self.tensor_keys, **keys)
        self._set_io_keys()
        return self

    def _set_io_keys(self) -> None:
        k = self.tensor_keys
        self.action_key, self.action_mask_key = k.action, k.action_mask
        self.target_return_key, self.is_init_key, self.replan_key = k.target_return, k.is_init, k.replan
        if self._front:
            # the window holds what the generator reads: the front modules' output
            self.observation_key = self.trajectory_generator.module[-1].in_keys[0]
            alias = {"observation": k.observation, "action_mask": k.action_mask}
            produced, env_in = set(), []
            for m in self._front:
                env_in += [alias.get(key, key) for key in m.in_keys if key not in produced]
                produced.update(m.out_keys)
            self._front_alias = {key: src for key, src in alias.items() if key != src}
            obs_in = list(dict.fromkeys(env_in))
        else:
            self.observation_key, obs_in = k.observation, [k.observation]
        self.in_keys = [*obs_in, self.is_init_key, *self.state_keys]
        self.out_keys = [self.action_key, *[("next", s) for s in self.state_keys]]

    @property
    def spec(self) -> Composite:
        """What the actor writes: the action (``Bounded`` by the generator's bounds when it squashes,
        ``OneHot`` for discrete actions, else ``Unbounded``) and the next state (:meth:`state_specs`)."""
        gen = self.generator
        dtype = gen.action_low.dtype
        if gen.discrete:
            action = OneHot(gen.action_dim, dtype=dtype)
        elif gen.squash:
            action = Bounded(gen.action_low.detach().clone(), gen.action_high.detach().clone(),
                             shape=(gen.action_dim,), dtype=dtype)
        else:
            action = Unbounded(shape=(gen.action_dim,), dtype=dtype)
        return Composite({self.action_key: action, "next": Composite(self.state_specs())})

    def _encode(self, tensordict: TensorDictBase) -> None:
        """Run the modules in front of the generator on this step's entries; writes the generator's
        observation (``observation_key``) into ``tensordict``."""
        td = tensordict.copy()  # shallow: the front's intermediate keys and aliases stay out of the rollout
        for key, source in self._front_alias.items():
            if key not in td.keys(True) and source in td.keys(True):
                td.set(key, td.get(source))
        for module in self._front:
            module(td)
        tensordict.set(self.observation_key, td.get(self.observation_key))

    @property
    def generator(self):
        """The :class:`~torchrl_lpt.modules.TrajectoryGenerator` the actor steps (the last module's, with modules
        in front)."""
        gen = self.trajectory_generator
        return (gen.module[-1] if isinstance(gen, TensorDictSequential) else gen).module

    def set_target_return(self, target_return) -> None:
        """Change ``y`` (takes effect at the next episode start)."""
        self.target_return = check_target(target_return, "LPTActor: target_return")

    def state_specs(self) -> dict:
        gen = self.generator
        specs = {
            "lpt_z0": Unbounded(shape=self.latent_shape),
            "lpt_z": Unbounded(shape=self.latent_shape),
            "lpt_obs": Unbounded(shape=(self.window, gen.obs_dim)),
            "lpt_action": Unbounded(shape=(self.window, gen.action_dim)),
            "lpt_step": Unbounded(shape=(1,), dtype=torch.int64),
            EPISODE_KEY: Unbounded(shape=(1,), dtype=torch.int64),
        }
        return specs

    def make_tensordict_primer(self):
        """The ``TensorDictPrimer`` that registers (and zeroes at reset) the actor's per-env state."""
        return self._window.primer()

    # ------------------------------------------------------------------
    def plan(self, n: int, y: torch.Tensor | None = None, device=None,
             observation: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Infer ``n`` plans; returns ``(z0, z)``, each ``[n, *latent_shape]``. ``observation`` ``[n, obs_dim]``: where
        each plan starts acting (needed with ``plan_bank_start_k``; the actor passes the env's)."""
        y = self.target_return if y is None else torch.as_tensor(y, dtype=torch.float32)
        y = y.to(device).expand(n) if y.ndim == 0 else y.to(device)
        gen = self.generator
        if self.plan_start.device not in (None, gen.obs_loc.device):  # drawn where the observations are normalised
            self.plan_start = self.plan_start.to(gen.obs_loc.device)
        z0_init = draw_starts(self.plan_start, y, observation=observation, normalize=gen.normalize_observation)
        z0_init = None if z0_init is None else z0_init.to(device, gen.obs_loc.dtype)  # the modules' (.double())
        with torch.enable_grad():
            z0 = infer_plan(self.prior, self.return_head, y, self.latent_shape, guidance_weight=self.guidance_weight,
                            n_steps=self.langevin_steps, step_size=self.langevin_step_size, noise=self.langevin_noise,
                            z0_init=z0_init)
        return z0, self.latent(z0)

    def _start_kw(self, obs: torch.Tensor, idx: torch.Tensor) -> dict:
        """``plan``'s ``observation=`` for the envs ``idx``, only where the draw needs it (so that a ``plan``
        overridden with the older ``(n, y, device)`` signature keeps working)."""
        return {"observation": obs[idx]} if self.plan_start.start_k else {}

    @torch.no_grad()
    def latent(self, z0: torch.Tensor) -> torch.Tensor:
        """``z = U(z0)`` ``[n, *latent_shape]`` of plans ``z0`` ``[n, *latent_shape]`` (the prior's map)."""
        return self.prior(TensorDict({self._z0_key: z0}, batch_size=[z0.shape[0]])).get(self._latent_key)

    def _sampling(self) -> bool:
        if self.sample is not None:
            return self.sample
        return exploration_type() == ExplorationType.RANDOM

    def _targets(self, td: TensorDictBase, idx: torch.Tensor, device) -> torch.Tensor:
        """``y`` ``[len(idx)]`` for the envs ``idx``: the tensordict's ``target_return`` if present."""
        y = td.get(self.target_return_key, None)
        if y is not None:
            y = y.reshape(td.shape[0], -1)[:, 0][idx].float()
            return check_target(y, f"LPTActor: {self.target_return_key!r} of envs {idx.tolist()}").to(device)
        y = self.target_return.to(device)
        return y.expand(len(idx)) if y.ndim == 0 else y.reshape(-1)[idx]

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        # acting is inference: no dropout, whatever mode the loss left the modules in. Each step
        # runs the generator only; the prior and the return head run when a plan is made
        # (_plan_for); eval_mode leaves a module already in eval mode alone (no per-step walk of
        # the 124 modules of the UNet prior, no train()/eval() of all of them)
        with eval_mode(self.trajectory_generator):
            if self._front:
                self._encode(tensordict)
            return self._act(tensordict)

    def _plan_for(self, td: TensorDictBase, obs: torch.Tensor, idx: torch.Tensor, device):
        """``plan()`` for the envs ``idx`` of the acting batch, with the prior and the return head in eval mode."""
        with eval_mode(self.prior, self.return_head):
            return self.plan(len(idx), self._targets(td, idx, device), device, **self._start_kw(obs, idx))

    def _act(self, tensordict: TensorDictBase) -> TensorDictBase:
        gen = self.generator
        td, obs, is_init, state = self._window.begin(tensordict, observation_key=self.observation_key,
                                                     obs_dim=gen.obs_dim, is_init_key=self.is_init_key)
        N, device = obs.shape[0], obs.device
        # (windows and step counters of the envs with is_init are zeroed already)
        # the plan is passed on to "next" as a copy: root and next never share a tensor
        z0, z = state["lpt_z0"].clone(), state["lpt_z"].clone()
        past_obs, past_act, step = state["lpt_obs"], state["lpt_action"], state["lpt_step"].reshape(N)
        episode = state[EPISODE_KEY].reshape(N).clone()
        kv, zkv, held, held_step = self._held_rows(N, device)  # the actor's cache rows, and whose they are
        if is_init.any():
            idx = is_init.nonzero().squeeze(-1)
            new_z0, new_z = self._plan_for(td, obs, idx, device)
            z0[idx], z[idx] = new_z0, new_z
            episode[idx] = torch.tensor([next(self._episodes) for _ in range(len(idx))], device=device)
            if kv is not None:
                zkv[idx] = self.kv_cache.latent_kv(new_z)
                held[idx], held_step[idx] = episode[idx], 0
        replan = td.get(self.replan_key, None)
        replan = None if replan is None else replan.reshape(N).bool() & ~is_init
        if replan is not None and replan.any():
            # a new plan, same episode: the window and the step counter stay
            idx = replan.nonzero().squeeze(-1)
            z0[idx], z[idx] = self._plan_for(td, obs, idx, device)
            held[idx] = -1  # its cached keys/values belong to the old plan: the window from now on

        # envs whose cache row the actor holds at this step; the others (another episode, a step acted
        # already: the same tensordict given twice, a replan, no cache) are acted from their window
        cached = (episode == held) & (held_step == step)
        pred = None
        if cached.any():
            # a reset env's stale cache needs no clearing: its step counter (now 0) masks it
            prev_action = past_act[:, -1] if self.window else torch.zeros(N, gen.action_dim, device=device)
            # the actor-held cache is only ever passed back as returned: it is advanced in place
            pred, kv = self.kv_cache.step(obs, prev_action, step, kv, zkv, reuse=True)
        if not cached.all():
            window_pred = self._window_action(obs, past_obs, past_act, step, z)
            pred = window_pred if pred is None else torch.where(cached[:, None], pred, window_pred)
        action = self._select(pred, td.get(self.action_mask_key, None))

        td.set(self.action_key, action)
        new_state = {"lpt_z0": z0, "lpt_z": z, **self._window.advance(state, {"lpt_obs": obs, "lpt_action": action})}
        new_state[EPISODE_KEY] = episode.reshape(N, 1)
        if kv is not None:  # the rows not cached now are not theirs: the window for the rest of their episode
            self._rows = (kv, zkv, torch.where(cached, held, torch.full_like(held, -1)), step + 1)
        return self._window.end(tensordict, td, new_state)

    def _held_rows(self, N: int, device):
        """The actor-held cache for ``N`` envs: ``(kv, zkv, episode id, step)`` per row; fresh rows hold none
        (episode -1), and without a cache ``kv`` and ``zkv`` are None."""
        none = torch.full((N,), -1, dtype=torch.int64, device=device)
        if self.kv_cache is None:
            return None, None, none, none.clone()
        rows = self._rows
        if rows is None or rows[0].shape[0] != N or rows[0].device != torch.device(device):
            kv = torch.zeros(N, *self.kv_cache.state_shape(), device=device)
            zkv = torch.zeros(N, *self.kv_cache.latent_shape(), device=device)
            return kv, zkv, none, none.clone()
        # not copied: only the actor holds these rows, and what it writes into them (new plans' latent
        # keys/values, new episode ids) is what it stores back at the end of the call
        return rows

    def _window_action(self, obs, past_obs, past_act, step, z) -> torch.Tensor:
        """The prediction from the window of the last ``K`` steps: ``[N, act]``. At an episode's start the
        window holds fewer steps; envs are grouped by how many, so that no window is padded."""
        N, device, gen = obs.shape[0], obs.device, self.generator
        obs_win = with_newest(past_obs, obs)  # [N, K, obs]
        act_win = with_newest(past_act, torch.zeros(N, gen.action_dim, device=device))  # this step's: unknown
        K = obs_win.shape[1]
        timestep = window_timesteps(step, K)  # [N, K], negative before the episode's start
        length = (step + 1).clamp(max=K)  # [N] steps of the episode in the window
        lengths = length.unique().tolist()
        if len(lengths) == 1:  # (one window length: the usual case, no grouping)
            n = lengths[0]
            return gen(obs_win[:, K - n:], act_win[:, K - n:], z, timestep=timestep[:, K - n:])[:, -1]
        pred = obs.new_empty(N, gen.action_dim)
        for n in lengths:
            rows = (length == n).nonzero().squeeze(-1)
            pred[rows] = gen(obs_win[rows, K - n:], act_win[rows, K - n:], z[rows], timestep=timestep[rows, K - n:])[:, -1]
        return pred

    def _select(self, pred: torch.Tensor, action_mask: torch.Tensor | None) -> torch.Tensor:
        gen = self.generator
        sample = self._sampling()
        if not gen.discrete:
            if not sample:
                return pred
            action = pred + gen.action_std * torch.randn_like(pred)
            return torch.maximum(torch.minimum(action, gen.action_high), gen.action_low) if gen.squash else action
        return discrete_action(pred, action_mask, sample)


def _split_generator(trajectory_generator) -> list:
    """The modules in front of the :class:`~torchrl_lpt.modules.TrajectoryGenerator` (``[]`` for a plain
    ``TensorDictModule`` around one); a ``TypeError`` naming what was given otherwise."""
    def steps(m):
        return isinstance(m, TensorDictModule) and hasattr(m.module, "blocks")

    if steps(trajectory_generator):
        return []
    if isinstance(trajectory_generator, TensorDictSequential) and len(trajectory_generator.module) \
            and steps(trajectory_generator.module[-1]):
        return list(trajectory_generator.module[:-1])
    last = ""
    if isinstance(trajectory_generator, TensorDictSequential) and len(trajectory_generator.module):
        last = f" ending with {type(trajectory_generator.module[-1]).__name__}"
    raise TypeError(
        "LPTActor acts through the generator's incremental interface (KV cache, window with "
        "absolute timesteps), which keys cannot carry: trajectory_generator must be a TensorDictModule around a "
        "TrajectoryGenerator, or a TensorDictSequential whose last module is one (per-step modules in front), "
        f"got {type(trajectory_generator).__name__}{last}")
