"""Locomotion datasets from SAC snapshots: sizes, episode boundaries, metadata, determinism, round trip."""
from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

from torchrl_lpt.data import TrajectoryDataset, dataset_summary, load_minari_dataset, minari_io
from torchrl_lpt.data.references import D4RL_REF_SCORES
from torchrl_lpt.generators import GENERATORS, get_generator, locomotion
from torchrl_lpt.generators.sac import SACConfig, export, train

STEPS = 300
N_ENVS = 3


@pytest.fixture(scope="module")
def policies(tmp_path_factory):
    """A tiny, barely trained Hopper run (snapshots at 0, 100, ..., 400), shipped with medium = step 400."""
    tmp = tmp_path_factory.mktemp("hopper_sac")
    cfg = SACConfig(env_id="Hopper-v5", total_steps=400, init_random_steps=200, frames_per_batch=100,
                    eval_every=100, eval_episodes=1, eval_max_steps=20, hidden=(16, 16), batch_size=32,
                    buffer_size=1000, updates_per_step=0.1, medium_return=1e9)
    train(cfg, tmp / "run", progress=False, log=lambda _: None)
    return export(tmp / "run", tmp / "policies", medium="step_0000400.pt", max_snapshots=None)


def _episodes(dataset_id, root):
    return list(load_minari_dataset(dataset_id, root).iterate_episodes())


def test_all_six_datasets_are_registered():
    names = {f"{e}-{k}" for e in ("hopper", "walker2d", "halfcheetah") for k in ("medium", "medium-replay")}
    assert names <= set(GENERATORS)
    assert all(get_generator(n) is locomotion for n in names)
    assert locomotion.DEFAULT_STEPS["hopper-medium"] == 1_000_000
    assert locomotion.DEFAULT_STEPS["hopper-medium-replay"] is None  # SAC's own steps to medium


def test_medium_has_the_asked_size_and_clean_episode_boundaries(policies, tmp_path):
    path = locomotion.generate("hopper-medium", steps=STEPS, root=tmp_path, policy_dir=policies, n_envs=N_ENVS,
                               progress=False)
    assert path == tmp_path / "torchrl_lpt" / "hopper-medium-v0"
    episodes = _episodes("torchrl_lpt/hopper-medium-v0", tmp_path)
    assert sum(len(ep.rewards) for ep in episodes) == STEPS
    n_term = 0
    for ep in episodes:
        assert ep.observations.shape == (len(ep.rewards) + 1, 11) and ep.actions.shape == (len(ep.rewards), 3)
        assert ep.observations.dtype == np.float64 and ep.actions.dtype == np.float32
        # exactly one done flag, on the last step, and never both
        assert not ep.terminations[:-1].any() and not ep.truncations[:-1].any()
        assert ep.terminations[-1] != ep.truncations[-1]
        z, angle = ep.observations[-1, 0], ep.observations[-1, 1]
        fell = not (0.7 < z and abs(angle) < 0.2)  # Hopper-v5's unhealthy test on the final state
        assert bool(ep.terminations[-1]) == fell
        n_term += bool(ep.terminations[-1])
    assert n_term >= len(episodes) - N_ENVS  # an untrained hopper falls; only the size cuts the others
    assert n_term > 0


def test_medium_metadata_and_env_spec_match_minari_mujoco(policies, tmp_path):
    locomotion.generate("hopper-medium", steps=STEPS, root=tmp_path, policy_dir=policies, n_envs=N_ENVS,
                        progress=False)
    dataset = load_minari_dataset("torchrl_lpt/hopper-medium-v0", tmp_path)
    meta = dataset.storage.metadata
    assert (meta["ref_min_score"], meta["ref_max_score"]) == D4RL_REF_SCORES["hopper"]
    assert dataset.spec.env_spec.id == "Hopper-v5" and dataset.spec.env_spec.max_episode_steps == 1000
    ref_env = gym.make("Hopper-v5")
    assert dataset.observation_space == ref_env.observation_space
    assert dataset.action_space == ref_env.action_space
    settings = meta["torchrl_lpt"]
    assert settings["schedule"] == [{"first_step": 0, "policy": "step_0000400.pt",
                                     "eval_return": settings["medium_eval_return"]}]
    assert settings["steps"] == STEPS and settings["terminated"] + settings["truncated"] == dataset.total_episodes
    assert dataset.recover_environment(eval_env=True).spec.id == "Hopper-v5"


def test_generation_is_deterministic_per_seed(policies, tmp_path):
    def arrays(root, seed):
        locomotion.generate("hopper-medium", steps=STEPS, root=root, seed=seed, policy_dir=policies, n_envs=N_ENVS,
                            progress=False)
        eps = _episodes("torchrl_lpt/hopper-medium-v0", root)
        return np.concatenate([ep.observations.ravel() for ep in eps]), np.concatenate([ep.actions.ravel() for ep in eps])

    a, b, c = arrays(tmp_path / "a", 0), arrays(tmp_path / "b", 0), arrays(tmp_path / "c", 1)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert a[1].shape != c[1].shape or not np.array_equal(a[1], c[1])


def test_round_trip_through_trajectory_dataset(policies, tmp_path):
    locomotion.generate("hopper-medium", steps=STEPS, root=tmp_path, policy_dir=policies, n_envs=N_ENVS,
                        progress=False)
    episodes = _episodes("torchrl_lpt/hopper-medium-v0", tmp_path)
    ds = TrajectoryDataset.from_minari("torchrl_lpt/hopper-medium-v0", root=tmp_path)
    assert len(ds) == len(episodes) and ds.obs_dim == 11 and ds.action_dim == 3
    assert ds.ref_scores == D4RL_REF_SCORES["hopper"]
    np.testing.assert_allclose(ds.returns.numpy(), [ep.rewards.sum() for ep in episodes], rtol=1e-5)
    assert int(ds.lengths.sum()) == STEPS
    first = episodes[0]
    np.testing.assert_allclose(ds.data["observation"][0, : len(first.rewards)].numpy(), first.observations[:-1],
                               rtol=1e-6)


def test_schedule_replays_warmup_then_the_snapshot_series():
    index = {"medium": "m.pt", "medium_env_steps": 40_000, "init_random_steps": 10_000,
             "snapshots": [{"file": f"s{k}.pt", "env_steps": k} for k in (0, 5000, 10_000, 20_000, 30_000, 40_000)]}
    assert locomotion.schedule(index, "medium") == [(0, "m.pt")]
    # warm-up is uniform random; then the latest snapshot at or before each step; medium itself not used
    assert locomotion.schedule(index, "medium-replay") == [(0, None), (10_000, "s10000.pt"), (20_000, "s20000.pt"),
                                                           (30_000, "s30000.pt")]
    assert locomotion.schedule(index, "medium-replay", steps=4000) == [(0, None), (1000, "s10000.pt"),
                                                                       (2000, "s20000.pt"), (3000, "s30000.pt")]


def test_medium_replay_defaults_to_the_steps_sac_took(policies, tmp_path):
    locomotion.generate("hopper-medium-replay", root=tmp_path, policy_dir=policies, n_envs=N_ENVS, progress=False)
    dataset = load_minari_dataset("torchrl_lpt/hopper-medium-replay-v0", tmp_path)
    assert dataset.total_steps == 400  # the tiny run's medium snapshot is at step 400
    schedule = dataset.storage.metadata["torchrl_lpt"]["schedule"]
    assert [(s["first_step"], s["policy"]) for s in schedule] == [
        (0, "uniform random"), (200, "step_0000200.pt"), (300, "step_0000300.pt")]


def test_reuses_an_existing_dataset_unless_forced(policies, tmp_path, capsys):
    locomotion.generate("hopper-medium", steps=STEPS, root=tmp_path, policy_dir=policies, n_envs=N_ENVS,
                        progress=False)
    capsys.readouterr()
    locomotion.generate("hopper-medium", steps=STEPS + 1, root=tmp_path, policy_dir=policies, n_envs=N_ENVS,
                        progress=False)
    assert "reusing" in capsys.readouterr().out
    assert dataset_summary("torchrl_lpt/hopper-medium-v0", tmp_path)["total_steps"] == STEPS


def test_bad_input_is_refused_before_any_work(policies, tmp_path):
    with pytest.raises(KeyError, match="hopper-expert"):
        locomotion.generate("hopper-expert", root=tmp_path)
    with pytest.raises(FileNotFoundError, match="generators.sac export"):
        locomotion.generate("walker2d-medium", root=tmp_path, policy_dir=tmp_path / "nothing")
    with pytest.raises(ValueError, match="steps"):
        locomotion.generate("hopper-medium", steps=0, root=tmp_path, policy_dir=policies)
    with pytest.raises(ValueError, match="Hopper-v5"):  # a hopper series shipped as walker2d's
        locomotion.generate("walker2d-medium", root=tmp_path, policy_dir=policies)
    assert not (tmp_path / "torchrl_lpt").exists()


def test_index_lists_only_shipped_files(policies, tmp_path):
    index = json.loads((policies / "index.json").read_text())
    assert index["medium"] == "step_0000400.pt" and index["env_id"] == "Hopper-v5"
    assert sorted(p.name for p in policies.glob("*.pt")) == sorted(s["file"] for s in index["snapshots"])


SHIPPED = sorted(env for env in locomotion.ENVS if (locomotion.POLICY_ROOT / env / "index.json").is_file())


def test_every_env_has_shipped_policies():
    """All six datasets regenerate from a fresh clone (issue #14): a series for each of the three envs."""
    assert SHIPPED == sorted(locomotion.ENVS)


@pytest.mark.parametrize("env", SHIPPED)
def test_the_shipped_policies_generate_both_datasets(env, tmp_path):
    index, _ = locomotion.load_policy_index(env)  # the package's own series
    expert = D4RL_REF_SCORES[env][1]
    assert index["medium_eval_return"] >= index["medium_return"] == pytest.approx(expert / 3, rel=1e-3)
    for name in (f"{env}-medium", f"{env}-medium-replay"):
        locomotion.generate(name, steps=200, root=tmp_path, progress=False)
        assert dataset_summary(locomotion.dataset_id(name), tmp_path)["total_steps"] == 200
    schedule = minari_io.read_metadata(f"torchrl_lpt/{env}-medium-replay-v0", tmp_path)["torchrl_lpt"]["schedule"]
    assert schedule[0]["policy"] == "uniform random" and len(schedule) > 2


@pytest.mark.parametrize("env", SHIPPED)
def test_the_shipped_medium_policy_runs_like_a_medium_one(env, tmp_path):
    """The snapshots shipped in the package load, and their medium policy earns a medium-like normalised
    return (D4RL's medium datasets: hopper ~44, halfcheetah ~40; an untrained policy scores ~0-5)."""
    index, _ = locomotion.load_policy_index(env)
    assert index["env_id"] == locomotion.ENVS[env]
    locomotion.generate(f"{env}-medium", steps=2000, root=tmp_path, n_envs=2, progress=False)  # 1000 steps each
    ds = TrajectoryDataset.from_minari(f"torchrl_lpt/{env}-medium-v0", root=tmp_path)
    lo, hi = D4RL_REF_SCORES[env]
    score = 100 * (float(ds.returns.max()) - lo) / (hi - lo)
    assert 20 < score < 80, (env, score)


def test_every_shipped_policy_file_is_tracked_by_git():
    """A snapshot that ``.gitignore`` hides is present here but missing from a clean clone (it happened once:
    the ignore rule's exception still named an old folder)."""
    import shutil
    import subprocess

    repo = locomotion.POLICY_ROOT.parents[2]
    if shutil.which("git") is None or not (repo / ".git").exists():
        pytest.skip("not a git checkout")
    files = sorted(str(p.relative_to(repo)) for p in locomotion.POLICY_ROOT.glob("*/*") if p.is_file())
    assert files
    ignored = subprocess.run(["git", "check-ignore", "--no-index", *files], cwd=repo, capture_output=True, text=True)
    assert ignored.stdout.split() == [], f"git ignores shipped files: {ignored.stdout.split()}"
