"""Franka Kitchen under mujoco 4: the joint-type patch, and the env's own task logic through our factories."""
from __future__ import annotations

import functools

import mujoco
import numpy as np
import pytest
import torch

from torchrl_lpt.envs.kitchen import (KITCHEN_TASKS, kitchen_tasks_for, make_kitchen_env, make_kitchen_torchrl_env,
                                      mujoco_joint_types_broken, patch_mujoco_joint_types)

MIXED = KITCHEN_TASKS["mixed"]
HINGE_SLIDE_FREE = """<mujoco><worldbody>
  <body><joint name="hinge" type="hinge"/><geom size=".1" mass="1"/></body>
  <body pos="1 0 0"><joint name="slide" type="slide"/><geom size=".1" mass="1"/></body>
  <body pos="2 0 0"><freejoint name="free"/><geom size=".1" mass="1"/></body>
</worldbody></mujoco>"""


def _set_to_goal(env, task: str) -> None:
    """Put ``task``'s object joints at the env's own goal (``env.goal``, ``OBS_ELEMENT_INDICES``)."""
    from gymnasium_robotics.envs.franka_kitchen.kitchen_env import OBS_ELEMENT_INDICES

    u = env.unwrapped
    u.data.qpos[OBS_ELEMENT_INDICES[task]] = u.goal[task]
    mujoco.mj_forward(u.model, u.data)


def test_patch_fixes_the_joint_helpers_and_is_idempotent():
    from gymnasium_robotics.utils import mujoco_utils

    model = mujoco.MjModel.from_xml_string(HINGE_SLIDE_FREE)
    data = mujoco.MjData(model)
    data.qpos[:] = np.arange(model.nq)
    patched = patch_mujoco_joint_types()
    assert patched == mujoco_joint_types_broken()
    assert patch_mujoco_joint_types() == patched  # a second call changes nothing
    if patched:
        shim = mujoco_utils.mujoco
        assert shim.mjtJoint.mjJNT_HINGE == int(mujoco.mjtJoint.mjJNT_HINGE) and type(shim.mjtJoint.mjJNT_HINGE) is int
        assert shim.mj_name2id is mujoco.mj_name2id and shim.mjtObj is mujoco.mjtObj  # the rest is the real module
        assert not isinstance(shim._real, type(shim))  # not wrapped twice
    # hinge and slide (the assertion that failed) and free joints read their qpos / qvel slices
    assert mujoco_utils.get_joint_qpos(model, data, "hinge").tolist() == [0.0]
    assert mujoco_utils.get_joint_qpos(model, data, "slide").tolist() == [1.0]
    assert mujoco_utils.get_joint_qpos(model, data, "free").tolist() == [2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]
    mujoco_utils.set_joint_qpos(model, data, "slide", 0.5)
    mujoco_utils.set_joint_qvel(model, data, "hinge", 0.25)
    assert data.qpos[1] == 0.5 and data.qvel[0] == 0.25
    assert mujoco_utils.get_joint_qvel(model, data, "hinge").tolist() == [0.25]


def test_reset_and_step_follow_the_env_task_logic():
    env = make_kitchen_env("mixed", seed=0)
    obs, info = env.reset(seed=0)
    assert obs["observation"].shape == (59,)
    assert set(obs["achieved_goal"]) == set(obs["desired_goal"]) == set(MIXED)
    assert {t: obs["desired_goal"][t].shape for t in MIXED} == {
        "microwave": (1,), "kettle": (7,), "bottom burner": (2,), "light switch": (2,)}
    assert sorted(info["tasks_to_complete"]) == sorted(MIXED) and info["episode_task_completions"] == []
    assert env.spec.max_episode_steps == 280 and env.unwrapped.remove_task_when_completed
    for _ in range(5):  # small random joint velocities complete nothing
        obs, reward, terminated, truncated, info = env.step(0.1 * env.action_space.sample())
        assert reward == 0.0 and not terminated and not truncated
        assert obs["observation"].shape == (59,) and np.isfinite(obs["observation"]).all()
    assert info["episode_task_completions"] == [] and len(info["tasks_to_complete"]) == 4


def test_a_task_at_its_goal_is_rewarded_once():
    from gymnasium_robotics.envs.franka_kitchen.kitchen_env import BONUS_THRESH

    env = make_kitchen_env("mixed", seed=0)
    env.reset(seed=0)
    _set_to_goal(env, "microwave")
    obs, reward, terminated, _, info = env.step(np.zeros(9, dtype=np.float32))
    gap = np.linalg.norm(obs["achieved_goal"]["microwave"] - obs["desired_goal"]["microwave"])
    assert gap < BONUS_THRESH
    assert reward == 1.0 and not terminated
    assert info["step_task_completions"] == ["microwave"] and info["episode_task_completions"] == ["microwave"]
    assert "microwave" not in info["tasks_to_complete"] and len(info["tasks_to_complete"]) == 3
    obs, reward, _, _, info = env.step(np.zeros(9, dtype=np.float32))  # still open: not counted again
    assert reward == 0.0 and info["episode_task_completions"] == ["microwave"]
    env.reset(seed=1)  # a new episode asks for every task again
    assert env.unwrapped.episode_task_completions == [] and len(env.unwrapped.tasks_to_complete) == 4


def test_all_target_tasks_end_the_episode_with_return_four():
    env = make_kitchen_env("partial", seed=0)
    env.reset(seed=0)
    for task in KITCHEN_TASKS["partial"]:
        _set_to_goal(env, task)
    _, reward, terminated, _, info = env.step(np.zeros(9, dtype=np.float32))
    assert reward == 4.0 and terminated
    assert sorted(info["episode_task_completions"]) == sorted(KITCHEN_TASKS["partial"])


def test_task_lists_by_dataset_id():
    assert kitchen_tasks_for("D4RL/kitchen/mixed-v2") == MIXED
    assert kitchen_tasks_for("kitchen-partial-v0") == kitchen_tasks_for("D4RL/kitchen/complete-v2")
    with pytest.raises(KeyError, match="D4RL/kitchen/mixed-v2"):
        kitchen_tasks_for("D4RL/pointmaze/umaze-v2")


def test_torchrl_env_and_collector():
    from torchrl.collectors import Collector
    from torchrl.envs.utils import RandomPolicy, check_env_specs

    from torchrl_lpt.data import flatten_observation

    env = make_kitchen_torchrl_env("mixed")
    check_env_specs(env)
    assert list(env.observation_spec.keys()) == ["observation"]  # the goal Dicts are folded in
    assert env.observation_spec["observation"].shape == (83,) and env.action_spec.shape == (9,)
    # the same vector as the data's flattening (noise off: the two envs draw their noise differently)
    quiet = dict(robot_noise_ratio=0.0, object_noise_ratio=0.0)
    td = make_kitchen_torchrl_env("mixed", **quiet).reset()
    gym_env = make_kitchen_env("mixed", **quiet)
    raw, _ = gym_env.reset(seed=0)
    np.testing.assert_allclose(td["observation"].numpy(), flatten_observation(raw, gym_env.observation_space),
                               rtol=1e-6, atol=1e-7)

    policy = RandomPolicy(env.action_spec)
    collector = Collector(functools.partial(make_kitchen_torchrl_env, "mixed", max_episode_steps=6), policy,
                          frames_per_batch=8, total_frames=16)
    batches = list(collector)
    collector.shutdown()
    assert [b["observation"].shape for b in batches] == [torch.Size([8, 83])] * 2
    assert all(b["next", "done"].sum() >= 1 for b in batches)  # the 6-step limit resets inside a batch
    assert all((b["next", "reward"] == 0).all() for b in batches)


def test_parallel_evaluation_workers_build_the_patched_env():
    """``ParallelEnv`` workers are fresh processes: the factory registers gymnasium-robotics and patches there."""
    from tensordict.nn import TensorDictModule

    from torchrl_lpt.eval import evaluate

    still = TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], 9), in_keys=["observation"], out_keys=["action"])
    threads = torch.get_num_threads()
    result = evaluate(still, functools.partial(make_kitchen_torchrl_env, "mixed", max_episode_steps=5),
                      episodes=2, n_envs=2, max_steps=7, parallel=True, ref_scores=(0.0, 4.0))
    assert torch.get_num_threads() == threads
    assert result.lengths.tolist() == [5, 5] and result.returns.tolist() == [0.0, 0.0]
    assert result.normalized.tolist() == [0.0, 0.0] and result.success is None
