"""Minari's D4RL kitchen layout -> trajectory rows: flattening, return = target tasks completed, preset, eval env.

The dataset is written here (no download): short scripted episodes in ``FrankaKitchen-v1`` recorded the way
Minari's generation script records the demonstrations (``remove_task_when_completed=False``, so the stored
rewards count task-steps), under the id ``D4RL/kitchen/mixed-v2`` in a temporary Minari root.
"""
from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

from torchrl_lpt.data import TrajectoryDataset, dataset_summary, flatten_observation, observation_keys
from torchrl_lpt.data import write_minari_dataset
from torchrl_lpt.data.readers.kitchen import BONUS_THRESH, kitchen_task_rewards
from torchrl_lpt.envs.kitchen import KITCHEN_TASKS, make_kitchen_env

DATASET_ID = "D4RL/kitchen/mixed-v2"
STEPS = 10
# step -> tasks whose object joints are put at their goal before that step ("-task": back to the start)
PLANS = [{}, {3: ["microwave"]}, {2: ["microwave"], 5: ["light switch"]}, {4: ["bottom burner"], 7: ["-bottom burner"]}]
COMPLETIONS = [{}, {"microwave": 3}, {"microwave": 2, "light switch": 5}, {"bottom burner": 4}]  # first step done


def _stack(observations: list):
    if isinstance(observations[0], dict):
        return {k: _stack([o[k] for o in observations]) for k in observations[0]}
    return np.stack([np.array(o, copy=True) for o in observations])


def _rollout(env, plan: dict, seed: int) -> dict:
    """One scripted episode, Minari's episode layout (observations ``[T+1]``, the rest ``[T]``)."""
    from gymnasium_robotics.envs.franka_kitchen.kitchen_env import OBS_ELEMENT_INDICES

    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    u = env.unwrapped
    ep = {"observations": [obs], "actions": [], "rewards": [], "terminations": [], "truncations": []}
    for t in range(STEPS):
        for task in plan.get(t, ()):
            idx = OBS_ELEMENT_INDICES[task.lstrip("-")]
            u.data.qpos[idx] = u.robot_env.init_qpos[idx] if task.startswith("-") else u.goal[task]
            mujoco.mj_forward(u.model, u.data)
        action = 0.1 * env.action_space.sample()
        obs, reward, terminated, truncated, _ = env.step(action)
        for key, value in zip(("observations", "actions", "rewards", "terminations", "truncations"),
                              (obs, action, reward, terminated, truncated)):
            ep[key].append(value)
    return {k: _stack(v) if k == "observations" else np.asarray(v) for k, v in ep.items()}


@pytest.fixture(scope="module")
def kitchen_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("minari")
    env = make_kitchen_env("mixed", remove_task_when_completed=False, terminate_on_tasks_completed=False,
                           max_episode_steps=STEPS)
    episodes = [_rollout(env, plan, seed) for seed, plan in enumerate(PLANS)]
    write_minari_dataset(DATASET_ID, episodes, root=root, observation_space=env.observation_space,
                         action_space=env.action_space, env_spec=env.spec, eval_env_spec=make_kitchen_env("mixed").spec)
    return root, episodes


def test_bonus_thresh_is_the_envs():
    from gymnasium_robotics.envs.franka_kitchen import kitchen_env

    assert BONUS_THRESH == kitchen_env.BONUS_THRESH


def test_rows_shapes_and_return_is_the_completed_task_count(kitchen_root):
    root, episodes = kitchen_root
    ds = TrajectoryDataset.from_minari(DATASET_ID, root=root)
    assert (len(ds), ds.obs_dim, ds.action_dim, ds.max_length) == (4, 59 + 12 + 12, 9, STEPS)
    assert ds.data["observation"].shape == (4, STEPS, 83) and ds.data["action"].shape == (4, STEPS, 9)
    assert ds.returns.tolist() == [len(c) for c in COMPLETIONS] == [0, 1, 2, 1]
    for i, done in enumerate(COMPLETIONS):
        expected = np.zeros(STEPS)
        for step in done.values():
            expected[step] += 1
        assert ds.data["reward"][i].tolist() == expected.tolist(), i
    # the stored rewards (tasks at their goal, every step) count task-steps: not the score
    assert [float(ep["rewards"].sum()) for ep in episodes] == [0.0, 7.0, 13.0, 3.0]
    assert ds.metadata["kitchen_tasks"] == sorted(KITCHEN_TASKS["mixed"])
    from torchrl_lpt.data.references import D4RL_REF_SCORES

    assert ds.ref_scores == D4RL_REF_SCORES["kitchen"] == (0.0, 4.0) and ds.return_scale == 1.0
    assert not ds.data["terminated"].any()
    batch = ds.replay_buffer(batch_size=3, latent_shape=(4, 16), crop=True).sample()
    assert batch["observation"].shape[-1] == 83 and batch["return"].shape == (3,)
    summary = dataset_summary(DATASET_ID, root)  # `python -m torchrl_lpt.data info`: the same returns and refs
    assert summary["return"]["max"] == 2.0 and (summary["ref_min_score"], summary["ref_max_score"]) == (0.0, 4.0)


def test_flattened_key_order(kitchen_root):
    root, episodes = kitchen_root
    env = make_kitchen_env("mixed")
    tasks = ["bottom burner", "kettle", "light switch", "microwave"]  # sorted by name
    assert observation_keys(env.observation_space) == (
        [("observation",)] + [("achieved_goal", t) for t in tasks] + [("desired_goal", t) for t in tasks])
    ds = TrajectoryDataset.from_minari(DATASET_ID, root=root)
    obs = episodes[2]["observations"]
    manual = np.concatenate([obs["observation"]] + [obs["achieved_goal"][t] for t in tasks]
                            + [obs["desired_goal"][t] for t in tasks], axis=-1)[:-1]
    np.testing.assert_array_equal(ds.data["observation"][2].numpy(), manual.astype(np.float32))
    np.testing.assert_array_equal(ds.data["final_observation"][2].numpy(),
                                  flatten_observation(obs, env.observation_space)[-1])
    # microwave's goal sits at index 59 + 12 + 11 (the last desired_goal entry): -0.75
    assert ds.data["observation"][0, 0, 82].item() == pytest.approx(-0.75)


def test_relabelled_rewards_match_the_eval_env(kitchen_root):
    """The same scripted episodes in the evaluation env (D4RL's protocol) earn exactly the relabelled rewards."""
    _, episodes = kitchen_root
    eval_env = make_kitchen_env("mixed", max_episode_steps=STEPS)
    for seed, (plan, ep) in enumerate(zip(PLANS, episodes)):
        replay = _rollout(eval_env, plan, seed)
        np.testing.assert_array_equal(replay["actions"], ep["actions"])
        np.testing.assert_array_equal(kitchen_task_rewards(ep["observations"]), replay["rewards"])


def test_preset_and_example_env_factory(kitchen_root):
    from _examples import load_example

    from torchrl_lpt.data import minari_io
    from torchrl_lpt.presets import preset_for

    root, _ = kitchen_root
    meta = minari_io.read_metadata(DATASET_ID, root)
    assert preset_for(DATASET_ID, env_spec=meta["eval_env_spec"]).name == "kitchen-mixed"
    assert preset_for("D4RL/kitchen/partial-v2").name == "kitchen-partial"
    assert preset_for(DATASET_ID).env_target == 4.0 and preset_for(DATASET_ID).max_episode_steps == 280
    ds = TrajectoryDataset.from_minari(DATASET_ID, root=root)
    make_env, maze = load_example("lpt_d4rl").env_factory(ds, DATASET_ID, root)
    assert maze is None
    env = make_env()
    assert env.observation_spec["observation"].shape == (ds.obs_dim,)
    assert env.base_env._env.spec.max_episode_steps == 280
    assert sorted(env.base_env._env.unwrapped.tasks_to_complete) == ds.metadata["kitchen_tasks"]
    td = env.rollout(3)
    assert td["next", "observation"].shape == (3, ds.obs_dim) and td["next", "reward"].sum() == 0
    # the data's normaliser applies to the env's vector as to the data's rows
    normed = (td["observation"] - ds.obs_loc) / ds.obs_scale
    assert torch.isfinite(normed).all()
