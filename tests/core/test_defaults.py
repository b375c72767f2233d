"""One recommended model everywhere: the module factories' defaults are LPTConfig's, and what they build uses
its plan; returns are normalised from the data for every source that names no scale of its own."""
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import GymEnv
from torchrl.envs.utils import RandomPolicy

from _two_mode import two_mode_dataset
from torchrl_lpt import LPTLoss
from torchrl_lpt.config import LPTConfig
from torchrl_lpt.data import Episode, TrajectoryDataset
from torchrl_lpt.data.memmap import write_memmap
from torchrl_lpt.diagnostics import plan_diagnostics
from torchrl_lpt.eval import keep_num_threads
from torchrl_lpt.factory import FAR_RETURN_SCALE, dataset_spec, make_lpt_modules
from torchrl_lpt.modules import make_prior, make_return_head, make_trajectory_generator


def _likelihood(gen, head):
    """What shapes the likelihood and the posterior of z, read off the built modules."""
    g, h = gen.module, head.module
    z_weights = [g.embed_latent.weight, *(b.cross.kv.weight for b in g.blocks)]
    return {
        "action_std": g.action_std,
        "action_token_dropout": g.action_token_dropout,
        "dropout": g.drop.p,
        "context_length": g.context_length,
        # PyTorch's init draws U(-1/sqrt(fan_in), 1/sqrt(fan_in)); the paper's code N(0, 0.02)
        "z_init_default": all(float(w.detach().std()) > 0.04 for w in z_weights),
        "return_sigma": float(h.sigma),
    }


def test_module_factories_build_what_lptconfig_builds():
    cfg = LPTConfig()
    spec = {"obs_dim": 3, "action_dim": 2, "discrete": False, "obs_loc": torch.zeros(3), "obs_scale": torch.ones(3),
            "return_loc": 0.0, "return_scale": 1.0}
    torch.manual_seed(0)
    _, gen_cfg, head_cfg = make_lpt_modules(spec, cfg)
    torch.manual_seed(0)
    gen = make_trajectory_generator(3, 2, latent_shape=cfg.latent_shape)  # nothing but the sizes
    head = make_return_head(cfg.latent_shape)
    assert _likelihood(gen, head) == _likelihood(gen_cfg, head_cfg)
    assert _likelihood(gen, head)["z_init_default"] and gen.module.action_std == 0.5


def test_the_readme_quick_start_model_uses_its_plan_on_the_two_mode_toy():
    # The quick start's constructors with their defaults (README: make_prior / make_trajectory_generator /
    # make_return_head / LPTLoss), trained on a task where only z can tell the mode: K = 1 step, the
    # observation is noise, the action is +0.8 or -0.8 for the whole trajectory.
    torch.manual_seed(0)
    latent = (2, 16)
    prior = make_prior(latent)
    generator = make_trajectory_generator(2, 1, latent_shape=latent, context_length=1, hidden=32, n_layers=1,
                                          max_timestep=8)
    return_head = make_return_head(latent)
    loss = LPTLoss(prior, generator, return_head)
    data = two_mode_dataset(n_traj=32, horizon=6, high_fraction=0.5)
    rb = data.replay_buffer(16, latent_shape=latent)
    opt = torch.optim.AdamW(loss.parameters(), lr=2e-3)
    for _ in range(60):
        sample = rb.sample()
        out = loss(sample)
        (out["loss_action"] + out["loss_return"]).backward()
        opt.step()
        opt.zero_grad()
        loss.write_back_chains(rb, sample, out)
    held = two_mode_dataset(n_traj=16, horizon=6, high_fraction=0.5, seed=1).data
    d = plan_diagnostics(loss.eval(), held, target_return=6.0, posterior_steps=30, plan_steps=20, prior_draws=4)
    # knowing the mode is worth up to 0.8^2 / (2 * 0.5^2) = 1.28 nats per step against a prior plan
    assert d.info_gain > 0.1, d


def _pendulum_steps(frames=800):
    with keep_num_threads():
        env = GymEnv("Pendulum-v1")
        env.set_seed(0)
        collector = Collector(env, RandomPolicy(env.action_spec), frames_per_batch=frames, total_frames=frames)
        batch = next(iter(collector))
        collector.shutdown()
        env.close()
    return batch


def test_from_ted_on_a_collectors_output_normalises_the_returns_to_mean_0_std_1():
    steps = _pendulum_steps()  # 4 episodes of 200 steps, returns around -1000 to -1500
    data = TrajectoryDataset.from_ted(steps.reshape(-1), traj_key=("collector", "traj_ids"))
    assert len(data) == 4 and float(data.returns.max()) < -100
    spec = dataset_spec(data)
    _, _, head = make_lpt_modules(spec, LPTConfig(return_scale=None))
    y = head.module.normalize(data.returns)  # the model's units
    assert abs(float(y.mean())) < 1e-5
    assert float(y.std(unbiased=False)) == pytest.approx(1.0, rel=1e-5)


def _episodes(returns, horizon=4):
    rng = np.random.default_rng(0)
    return [Episode(rng.normal(size=(horizon, 2)).astype(np.float32), rng.uniform(-1, 1, (horizon, 1)).astype(np.float32),
                    np.full(horizon, r / horizon), terminated=False) for r in returns]


def test_every_source_without_a_scale_of_its_own_takes_the_returns_mean_and_std(tmp_path):
    returns = [-300.0, -250.0, -100.0, -50.0]
    eps = _episodes(returns)
    mem = TrajectoryDataset.from_memmap(write_memmap(tmp_path / "m", eps))
    for ds in (TrajectoryDataset.from_episodes(eps), mem):
        assert ds.return_loc == pytest.approx(np.mean(returns), rel=1e-6)
        assert ds.return_scale == pytest.approx(np.std(returns), rel=1e-6)
    # a scale given, or the official one of a named family, is kept (the paper's setting, loc 0)
    given = TrajectoryDataset.from_episodes(eps, return_scale=50.0)
    assert (given.return_loc, given.return_scale) == (0.0, 50.0)
    maze = TrajectoryDataset.from_episodes(eps, source="torchrl_lpt/maze2d-umaze-v0")
    assert (maze.return_loc, maze.return_scale) == (0.0, 100.0)
    # one return value: no spread to scale by
    flat = TrajectoryDataset.from_episodes(_episodes([3.0, 3.0]))
    assert (flat.return_loc, flat.return_scale) == (pytest.approx(3.0), 1.0)


def test_a_return_likelihood_far_from_the_returns_spread_warns_and_one_near_it_does_not():
    data = TrajectoryDataset.from_episodes(_episodes([-300.0, -250.0, -100.0, -50.0]))  # std 103
    spec = dataset_spec(data)
    with pytest.warns(UserWarning, match=r"1 x 1 = 1 is 0.0097x the training returns' standard deviation 103.1"):
        make_lpt_modules(spec, LPTConfig(return_scale=1.0))
    with pytest.warns(UserWarning, match=r"1 x 1e\+05 = 1e\+05 is 970x"):
        make_lpt_modules(spec, LPTConfig(return_scale=1e5))
    # what is compared is the head's width, return_sigma x return_scale: a wide scale with a narrow sigma
    # (a task preset's 0.1 of its official scale) is near the spread, the same scale at sigma 1 is not
    with pytest.warns(UserWarning, match=r"1 x 2000 = 2000 is 19.4x"):
        make_lpt_modules(spec, LPTConfig(return_scale=2000.0))
    with pytest.warns(UserWarning, match=r"0.001 x 103.1 = 0.1031 is 0.001x"):
        make_lpt_modules(spec, LPTConfig(return_scale="std", return_sigma=0.001))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        make_lpt_modules(spec, LPTConfig(return_scale=spec["return_std"] * FAR_RETURN_SCALE * 0.9))
        make_lpt_modules(spec, LPTConfig(return_scale="std"))
        make_lpt_modules(spec, LPTConfig(return_scale=None))
        make_lpt_modules(spec, LPTConfig(return_scale=2000.0, return_sigma=0.1))


def test_the_paper_flavour_of_a_preset_is_the_papers_model_and_nothing_else():
    from torchrl_lpt.presets import PAPER_MODEL, get_preset, preset_for

    ours, paper = get_preset("hopper"), get_preset("hopper", paper=True)
    assert (paper.action_std, paper.latent_init, paper.return_sigma) == (1.0, "gpt", 1.0)
    assert (paper.action_std, paper.latent_init, paper.return_sigma) == tuple(PAPER_MODEL.values())
    assert (ours.action_std, ours.latent_init) == (LPTConfig().action_std, LPTConfig().latent_init)
    differ = {k for k, v in ours.to_dict().items() if paper.to_dict()[k] != v}
    assert differ == set(PAPER_MODEL)
    assert preset_for("torchrl_lpt/maze2d-umaze-v0", paper=True).to_dict() == get_preset("maze2d-umaze", paper=True).to_dict()
    assert get_preset("hopper", paper=True, action_std=0.7).action_std == 0.7  # overrides still win


def test_every_task_preset_models_the_return_as_every_measured_row_did():
    """The presets' return sigma is the one of every docs/results.md row (0.1 of the official scale); the
    generic preset (data normalised by its own spread) keeps LPTConfig's one standard deviation."""
    from torchrl_lpt.presets import PRESETS, RETURN_SIGMA, get_preset

    assert RETURN_SIGMA == 0.1
    for name in PRESETS:
        expected = LPTConfig().return_sigma if name == "generic" else RETURN_SIGMA
        assert get_preset(name).return_sigma == expected, name
    assert get_preset("hopper", return_sigma=0.3).return_sigma == 0.3  # an override still wins


# Every LPTConfig field that a module, the loss or the actor also takes: (where, its argument's name).
SHARED_DEFAULTS = {
    "n_layers": ("TrajectoryGenerator", "n_layers"), "n_heads": ("TrajectoryGenerator", "n_heads"),
    "hidden": ("TrajectoryGenerator", "hidden"), "context_length": ("TrajectoryGenerator", "context_length"),
    "max_timestep": ("TrajectoryGenerator", "max_timestep"), "dropout": ("TrajectoryGenerator", "dropout"),
    "action_std": ("TrajectoryGenerator", "action_std"), "latent_init": ("TrajectoryGenerator", "latent_init"),
    "attention": ("TrajectoryGenerator", "attention"),
    "prior": ("make_prior", "kind"), "unet_dim": ("UNetPrior", "dim"), "unet_dim_mults": ("UNetPrior", "dim_mults"),
    "return_hidden": ("ReturnHead", "hidden"), "return_sigma": ("ReturnHead", "sigma"),
    "langevin_steps": ("LPTLoss", "langevin_steps"),
    "langevin_steps_persistent": ("LPTLoss", "langevin_steps_persistent"),
    "langevin_step_size": ("LPTLoss", "langevin_step_size"), "return_weight": ("LPTLoss", "return_weight"),
    "langevin_chunk": ("LPTLoss", "langevin_chunk"), "bucket_by_length": ("LPTLoss", "bucket_by_length"),
    "activation_checkpoint": ("TrajectoryGenerator", "activation_checkpoint"),
    "guidance_weight": ("LPTActor", "guidance_weight"), "plan_langevin_steps": ("LPTActor", "langevin_steps"),
    "plan_step_size": ("LPTActor", "langevin_step_size"),
    "plan_bank_start_k": ("LPTActor", "plan_bank_start_k"),
}
# Fields that a module takes under another form, and why their defaults differ.
NOT_SHARED = {
    "latent_tokens": "with latent_dim, the generator's latent_shape (checked below)",
    "latent_dim": "with latent_tokens, the generator's latent_shape (checked below)",
    "action_bound": "the modules take action_low / action_high from the env's action spec (no spec: unbounded)",
    "plan_init": "LPTActor(plan_init=None) starts from what it is given (a chain: 'chain', a bank: 'posteriors')",
    "plan_bank_k": "LPTActor(plan_bank_k=None) means planning.DEFAULT_BANK_K (checked below): None tells the rule "
                   "'plan_bank_k with plan_init=posteriors only' that none was given",
    "return_scale": "ReturnHead takes the number; the config's None means the dataset's (make_lpt_modules)",
    "plan_bank": "LPTActor takes the bank itself; the config names which one the factory builds",
}


def _defaults():
    import inspect

    from torchrl_lpt.actor import LPTActor
    from torchrl_lpt.modules.generator import TrajectoryGenerator
    from torchrl_lpt.modules.prior import UNetPrior
    from torchrl_lpt.modules.return_head import ReturnHead

    where = {"TrajectoryGenerator": TrajectoryGenerator, "UNetPrior": UNetPrior, "ReturnHead": ReturnHead,
             "LPTLoss": LPTLoss, "LPTActor": LPTActor, "make_prior": make_prior}
    return {name: {k: p.default for k, p in inspect.signature(obj).parameters.items()} for name, obj in where.items()}


def test_every_field_the_modules_share_with_lptconfig_has_its_default():
    cfg, defaults = LPTConfig(), _defaults()
    differ = {field: (getattr(cfg, field), defaults[obj][arg]) for field, (obj, arg) in SHARED_DEFAULTS.items()
              if tuple(np.atleast_1d(defaults[obj][arg])) != tuple(np.atleast_1d(getattr(cfg, field)))}
    assert not differ, f"LPTConfig default vs the module's: {differ}"
    assert tuple(defaults["TrajectoryGenerator"]["latent_shape"]) == cfg.latent_shape
    from torchrl_lpt.planning import DEFAULT_BANK_K

    assert defaults["LPTActor"]["plan_bank_k"] is None and DEFAULT_BANK_K == cfg.plan_bank_k
    # any other field that a module takes under its own name is listed in one of the two tables
    taken = {arg for params in defaults.values() for arg in params}
    unlisted = {f for f in cfg.to_dict() if f in taken} - set(SHARED_DEFAULTS) - set(NOT_SHARED)
    assert not unlisted, f"shared with a module but unchecked: {unlisted}"
