"""Presets and key=value overrides."""
import pytest

from torchrl_lpt.config import LPTConfig, apply_overrides
from torchrl_lpt.presets import PRESETS, fit_horizon, get_preset, preset_for


def test_presets_follow_the_appendix_tables():
    umaze, medium = get_preset("maze2d-umaze"), get_preset("maze2d-medium")
    assert (umaze.n_layers, umaze.n_heads, umaze.hidden, umaze.context_length, umaze.lr) == (1, 8, 128, 32, 1e-3)
    assert (medium.n_layers, medium.n_heads, medium.hidden, medium.context_length) == (3, 1, 192, 64)
    assert get_preset("connect-four").context_length == 4
    assert get_preset("hopper").env_target == 3600.0 and get_preset("hopper").return_scale == 1000.0
    assert umaze.latent_shape == (4, 128)
    for cfg in PRESETS.values():
        cfg.validate()


def test_preset_for_dataset_ids():
    assert preset_for("torchrl_lpt/maze2d-medium-v0").name == "maze2d-medium"
    assert preset_for("D4RL/pointmaze/large-v2").name == "maze2d-large"
    assert preset_for("mujoco/walker2d/medium-replay-v0").name == "walker2d"
    assert preset_for("D4RL/kitchen/partial-v2").name == "kitchen-partial"
    with pytest.raises(KeyError, match="no preset matches"):
        preset_for("atari/pong")


def test_overrides_parse_types_and_refuse_bad_input():
    cfg = apply_overrides(get_preset("maze2d-umaze"),
                          ["lr=3e-4", "batch_size=16", "latent_dim=none", "unet_dim_mults=1,2", "prior=mlp"])
    assert (cfg.lr, cfg.batch_size, cfg.latent_dim, cfg.unet_dim_mults, cfg.prior) == (3e-4, 16, None, (1, 2), "mlp")
    with pytest.raises(KeyError, match="unknown LPTConfig field 'lrr'"):
        apply_overrides(cfg, ["lrr=1"])
    with pytest.raises(ValueError, match="not of the form key=value"):
        apply_overrides(cfg, ["lr"])
    with pytest.raises(ValueError, match="prior='flow' is invalid"):
        apply_overrides(cfg, ["prior=flow"])
    with pytest.raises(ValueError, match="env_target=nan is invalid"):
        LPTConfig(env_target=float("nan"))
    with pytest.raises(KeyError, match="unknown preset"):
        get_preset("maze3d")


@pytest.mark.parametrize("field,bad", [
    ("return_sigma", 0.0), ("return_weight", -0.25), ("dropout", 1.0), ("weight_decay", -1e-4),
    ("langevin_steps_persistent", -1), ("plan_langevin_steps", -1), ("guidance_weight", -1.0),
    ("guidance_weight_ei", float("nan")), ("plan_bank_k", 0), ("plan_init", "bank"), ("plan_bank", "stored"),
    ("plan_bank_start_k", -1), ("plan_bank_start_k", 1.5),
])
def test_a_value_out_of_range_is_refused_when_the_config_is_made(field, bad):
    # before any training: a zero sigma divided the return term by zero, a negative planning step count
    # failed only when the first episode was planned, after the whole training run
    with pytest.raises(ValueError, match=f"LPTConfig.{field}=.* is invalid"):
        get_preset("maze2d-umaze", **{field: bad})
    get_preset("maze2d-umaze", plan_langevin_steps=0, langevin_steps_persistent=0, guidance_weight=0.0)  # edges: allowed


def test_antmaze_horizon_comes_from_the_env_spec():
    import json

    from gymnasium.envs.registration import EnvSpec

    large = json.dumps({"id": "AntMaze_Large-v4", "max_episode_steps": 1000})  # Minari metadata stores JSON
    cfg = preset_for("D4RL/antmaze/large-diverse-v1", env_spec=large)
    assert (cfg.name, cfg.max_episode_steps, cfg.max_timestep) == ("antmaze", 1000, 1000)
    umaze = preset_for("D4RL/antmaze/umaze-v1", env_spec=EnvSpec("AntMaze_UMaze-v4", max_episode_steps=700))
    assert (umaze.max_episode_steps, umaze.max_timestep) == (700, 700)
    assert preset_for("D4RL/antmaze/umaze-v1", env_spec=large, max_episode_steps=50).max_episode_steps == 50
    # an explicit preset takes the spec's horizon the same way
    assert fit_horizon(get_preset("antmaze"), large).max_episode_steps == 1000
    assert fit_horizon(get_preset("antmaze"), None) == get_preset("antmaze")


def test_own_data_picks_the_preset_from_the_env_family_or_is_told_about_generic():
    hopper = '{"id": "Hopper-v5", "max_episode_steps": 1000}'
    assert preset_for("me/my-runs-v0", env_spec=hopper).name == "hopper"
    assert preset_for("me/my-maze-v0", env_spec={"id": "PointMaze_Medium_Diverse_GR-v3"}).name == "maze2d-medium"
    with pytest.raises(KeyError, match=r"no preset matches dataset 'me/robot-v0' \(env 'MyRobot-v0'\).*--preset "
                                       r"NAME.*'generic'"):
        preset_for("me/robot-v0", env_spec={"id": "MyRobot-v0", "max_episode_steps": 400})
    generic = fit_horizon(get_preset("generic"), {"id": "MyRobot-v0", "max_episode_steps": 400})
    assert (generic.env_target, generic.return_scale, generic.max_episode_steps) == (None, None, 400)


def test_return_scale_std_puts_sigma_in_units_of_the_training_returns_spread():
    import numpy as np
    import torch

    from torchrl_lpt.data import Episode, TrajectoryDataset
    from torchrl_lpt.factory import build_loss, dataset_spec, return_scale

    rng = np.random.default_rng(0)
    returns = [0.0, 10.0, 20.0, 50.0, 170.0]
    episodes = []
    for y in returns:
        reward = np.zeros(4)
        reward[-1] = y
        episodes.append(Episode(rng.normal(size=(4, 3)).astype(np.float32),
                                rng.uniform(-1, 1, (4, 2)).astype(np.float32), reward))
    data = TrajectoryDataset.from_episodes(episodes, source="toy", return_scale=1000.0)
    spec = dataset_spec(data)
    base = get_preset("maze2d-umaze", hidden=16, n_heads=2, latent_dim=8, prior="mlp")

    cfg = apply_overrides(base, ["return_scale=std"])
    assert cfg.return_scale == "std"
    assert return_scale(spec, cfg) == pytest.approx(float(np.std(returns)))
    head = build_loss(spec, cfg).return_head
    scales = [m.return_scale for m in head.modules() if hasattr(m, "return_scale")
              and isinstance(getattr(m, "return_scale"), torch.Tensor)]
    assert scales and float(scales[0]) == pytest.approx(float(np.std(returns)))
    # a number is taken as given (the preset's official 100 too), None takes the dataset's (1000 above)
    assert return_scale(spec, apply_overrides(base, ["return_scale=250"])) == 250.0
    assert return_scale(spec, base) == 100.0
    assert return_scale(spec, apply_overrides(base, ["return_scale=none"])) == 1000.0
    with pytest.raises(ValueError, match="return_scale='spread' is invalid: expected > 0, 'std' or None"):
        apply_overrides(base, ["return_scale=spread"])
    with pytest.raises(ValueError, match="return_scale=-1.0 is invalid"):
        apply_overrides(base, ["return_scale=-1"])
    old = {k: v for k, v in spec.items() if k != "return_std"}  # a checkpoint written before the option
    with pytest.raises(ValueError, match="lacks; pass a number as return_scale"):
        return_scale(old, cfg)


def test_architecture_mismatch_names_overrides_that_restore_the_checkpoint():
    """The overrides the error suggests parse back into exactly the checkpoint's model fields."""
    from dataclasses import asdict

    from torchrl_lpt.checkpoint import check_architecture
    from torchrl_lpt.factory import MODEL_FIELDS

    saved = get_preset("maze2d-umaze", unet_dim_mults=(1, 2, 4))
    cfg = get_preset("maze2d-umaze", n_layers=2, hidden=64)
    with pytest.raises(ValueError, match="another model architecture") as err:
        check_architecture(asdict(saved), cfg)
    suggested = str(err.value).split("override the config with the checkpoint's: ")[1].rstrip(")").split()
    assert sorted(s.split("=")[0] for s in suggested) == ["hidden", "n_layers", "unet_dim_mults"]
    restored = apply_overrides(cfg, suggested)
    assert all(getattr(restored, k) == getattr(saved, k) for k in MODEL_FIELDS)
    check_architecture(asdict(saved), restored)  # no longer refused


def test_lpt_ei_is_its_own_planner_only_where_the_guidance_weight_can_act():
    from torchrl_lpt.config import LPTConfig

    assert LPTConfig().guidance_acts and "20 Langevin steps" in LPTConfig().planner
    assert not LPTConfig(plan_langevin_steps=0).guidance_acts  # the start is the plan: w enters nowhere
    assert not LPTConfig(guidance_weight_ei=1.0).guidance_acts
    bank = LPTConfig(plan_init="posteriors", plan_bank_k=64, plan_bank_start_k=8, plan_langevin_steps=0).planner
    assert "64 training trajectories" in bank and "8 of them that started nearest" in bank
    assert "no Langevin steps" in bank


def test_a_removed_option_is_refused_with_its_reason_as_a_kwarg_and_as_an_override():
    from dataclasses import replace

    from torchrl_lpt.config import REMOVED, LPTConfig

    for key in REMOVED:
        for make in (lambda: LPTConfig(**{key: 0.5}), lambda: replace(LPTConfig(), **{key: 0.5}),
                     lambda: get_preset("hopper", **{key: 0.5})):
            with pytest.raises((TypeError, KeyError), match=f"LPTConfig.{key} was removed"):
                make()
        with pytest.raises(KeyError, match=f"LPTConfig.{key} was removed .*override '{key}=0.5'"):
            apply_overrides(LPTConfig(), [f"{key}=0.5"])
        # an older checkpoint's config that still has the key loads (the key is dropped)
        assert LPTConfig.from_dict({**LPTConfig().to_dict(), key: 0.0}) == LPTConfig()


def test_every_field_has_a_role_and_the_experimental_ones_are_grouped_last():
    from dataclasses import fields

    from torchrl_lpt.config import LPTConfig

    roles = [LPTConfig.role(f.name) for f in fields(LPTConfig)]
    assert set(roles) == {"product", "paper", "experimental"}
    experimental = [f.name for f in fields(LPTConfig) if LPTConfig.role(f.name) == "experimental"]
    assert experimental == ["plan_bank", "plan_bank_k", "plan_bank_start_k"]
    first = roles.index("experimental")
    assert set(roles[first:first + len(experimental)]) == {"experimental"}  # one section
    assert LPTConfig.experimental_values("plan_init") == ("posteriors",)
    assert LPTConfig.experimental_values("return_scale") == ("std",)
    doc = LPTConfig.__doc__
    for name in experimental + ["latent_init", "env_target"]:
        assert name in doc


def test_the_option_table_of_docs_model_lists_every_field_with_its_default_and_role():
    import re
    from dataclasses import fields
    from pathlib import Path

    from torchrl_lpt.config import LPTConfig

    text = (Path(__file__).parents[2] / "docs" / "model.md").read_text()
    table = text.split("## Options: `LPTConfig`")[1].split("\n## ")[0]
    rows = {m[1]: (m[2], m[3]) for m in re.finditer(r"^\| `(\w+)` \| `([^`]*)` \| ([^|]+) \|", table, re.M)}
    cfg = LPTConfig()
    assert list(rows) == [f.name for f in fields(LPTConfig)]
    for name, (default, role) in rows.items():
        assert default == repr(getattr(cfg, name)), name
        assert role.split(";")[0].strip() == LPTConfig.role(name), name
        assert ("experimental value" in role) == bool(LPTConfig.experimental_values(name)), name


def test_planning_overrides_change_how_a_trained_model_plans_and_nothing_else():
    from torchrl_lpt.config import PLANNING_FIELDS, LPTConfig, apply_planning_overrides

    cfg = apply_planning_overrides(LPTConfig(), ["plan_init=posteriors", "plan_bank_k=64", "plan_langevin_steps=0"])
    assert (cfg.plan_init, cfg.plan_bank_k, cfg.plan_langevin_steps) == ("posteriors", 64, 0)
    assert all(LPTConfig.role(k) for k in PLANNING_FIELDS)
    with pytest.raises(KeyError, match="'hidden' is set by the trained model"):
        apply_planning_overrides(LPTConfig(), ["hidden=8"])
    with pytest.raises(ValueError, match="plan_bank_start_k chooses among posteriors: it needs plan_init=posteriors"):
        apply_planning_overrides(LPTConfig(), ["plan_bank_start_k=2"])
    with pytest.raises(ValueError, match="plan_langevin_steps=-1 is invalid"):
        apply_planning_overrides(LPTConfig(), ["plan_langevin_steps=-1"])
