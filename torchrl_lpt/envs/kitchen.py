"""Franka Kitchen (gymnasium-robotics ``FrankaKitchen-v1``) as D4RL evaluated it, under mujoco 4 too.

**The mujoco 4 fix.** gymnasium-robotics 1.4.2 reads a joint's type in
``gymnasium_robotics/utils/mujoco_utils.py`` (``get_joint_qpos`` line 192, and likewise
``get_joint_qvel``, ``set_joint_qpos``, ``set_joint_qvel``) as ``model.jnt_type[i]``, a
``numpy.int32``, and checks it with ``assert joint_type in (mujoco.mjtJoint.mjJNT_HINGE,
mujoco.mjtJoint.mjJNT_SLIDE)``. A tuple's ``in`` calls the *member's* ``__eq__`` first, and
mujoco 4's ``mjtJoint`` members answer ``False`` (not ``NotImplemented``) to a numpy integer
(``mjJNT_HINGE == np.int32(3)`` is False, ``np.int32(3) == mjJNT_HINGE`` and ``mjJNT_HINGE == 3``
are True). So every hinge and slide joint fails the assertion, and ``FrankaKitchen-v1`` cannot even
be built: its constructor reads the robot's joints. The ``==`` tests of the same functions (free,
ball) put the numpy value on the left and still work.

:func:`patch_mujoco_joint_types` gives that one module joint-type constants that are plain Python
ints of the same values (its global ``mujoco`` becomes a view of the real module whose ``mjtJoint``
holds ints; every other name is the real module's), so gymnasium-robotics' own code runs unchanged
and compares ints with ints. It patches only when the installed mujoco shows the fault (probed, not
read from a version number), only once, and is called by every factory here, so ``ParallelEnv``
workers (fresh processes) patch themselves. No file of site-packages is edited. Upstream, the fix
is one ``int(...)``: ``joint_type = int(model.jnt_type[joint_id])`` in those four functions
(report text in docs/data.md).

**The evaluation env** (:func:`make_kitchen_env`): D4RL's protocol -- the four target tasks of the
dataset (:data:`KITCHEN_TASKS`), each rewarded once (+1) the first step its objects are within
``BONUS_THRESH`` of their goal (the env's ``remove_task_when_completed=True``), the episode ends when
all are done or after 280 steps (D4RL's ``kitchen-*-v0`` horizon), so the return is the number of
tasks completed, 0-4 (D4RL's reference scores 0 / 4).
"""
from __future__ import annotations

import types
from typing import Sequence

import gymnasium as gym
import numpy as np

__all__ = [
    "KITCHEN_ENV_ID",
    "KITCHEN_HORIZON",
    "KITCHEN_TASKS",
    "kitchen_tasks_for",
    "mujoco_joint_types_broken",
    "patch_mujoco_joint_types",
    "make_kitchen_env",
    "make_kitchen_torchrl_env",
]

KITCHEN_ENV_ID = "FrankaKitchen-v1"
# D4RL registers kitchen-{complete,partial,mixed}-v0 with max_episode_steps=280 (d4rl/kitchen/__init__.py).
KITCHEN_HORIZON = 280
# The four target tasks of each D4RL kitchen dataset (D4RL's KitchenMicrowaveKettleLightSliderV0 and
# KitchenMicrowaveKettleBottomBurnerLightV0; the same lists in Minari's generation script,
# rodrigodelazcano/d4rl-minari-dataset-generation). Minari's datasets also carry them as the keys of
# the observation space's ``desired_goal``, which :func:`kitchen_tasks_for` prefers.
KITCHEN_TASKS: dict[str, tuple[str, ...]] = {
    "complete": ("microwave", "kettle", "light switch", "slide cabinet"),
    "partial": ("microwave", "kettle", "light switch", "slide cabinet"),
    "mixed": ("microwave", "kettle", "bottom burner", "light switch"),
}


def kitchen_tasks_for(name: str) -> tuple[str, ...]:
    """The target tasks of a kitchen dataset name or id (``"D4RL/kitchen/mixed-v2"``, ``"kitchen-partial-v0"``)."""
    lower = name.lower()
    hits = [k for k in KITCHEN_TASKS if k in lower]
    if "kitchen" not in lower or len(hits) != 1:
        raise KeyError(f"{name!r} names no D4RL kitchen dataset; expected one of "
                       f"{[f'D4RL/kitchen/{k}-v2' for k in KITCHEN_TASKS]} (or pass tasks= explicitly)")
    return KITCHEN_TASKS[hits[0]]


def mujoco_joint_types_broken() -> bool:
    """Whether ``numpy.int32 in (mjtJoint members)`` fails for a matching value (mujoco 4), i.e.
    whether gymnasium-robotics' joint helpers reject hinge and slide joints with this mujoco."""
    import mujoco

    hinge = mujoco.mjtJoint.mjJNT_HINGE
    return np.int32(int(hinge)) not in (hinge,)


def _int_joint_types(mujoco) -> types.SimpleNamespace:
    enum = mujoco.mjtJoint
    return types.SimpleNamespace(**{name: int(getattr(enum, name))
                                    for name in ("mjJNT_FREE", "mjJNT_BALL", "mjJNT_SLIDE", "mjJNT_HINGE")})


class _MujocoWithIntJointTypes(types.ModuleType):
    """The real ``mujoco`` module, except that ``mjtJoint`` holds plain ints (same values)."""

    torchrl_lpt_int_joint_types = True  # marks the view, whatever copy of this class made it (module reloads)

    def __init__(self, real):
        super().__init__(real.__name__)
        self._real = real
        self.mjtJoint = _int_joint_types(real)

    def __getattr__(self, name):  # everything but mjtJoint: the real module's
        return getattr(self._real, name)


def patch_mujoco_joint_types() -> bool:
    """Make gymnasium-robotics' joint helpers accept hinge / slide joints under mujoco 4 (see the module doc).

    Idempotent, and a no-op when the installed mujoco does not need it.

    Returns:
        True if ``gymnasium_robotics.utils.mujoco_utils`` is patched (now or before), False if no
        patch was needed.
    """
    from gymnasium_robotics.utils import mujoco_utils

    if getattr(mujoco_utils.mujoco, "torchrl_lpt_int_joint_types", False):
        return True
    if not mujoco_joint_types_broken():
        return False
    mujoco_utils.mujoco = _MujocoWithIntJointTypes(mujoco_utils.mujoco)
    return True


def _register() -> None:
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)


def make_kitchen_env(tasks: Sequence[str] | str = "mixed", *, max_episode_steps: int = KITCHEN_HORIZON,
                     seed: int | None = None, **kwargs) -> gym.Env:
    """The gymnasium ``FrankaKitchen-v1`` evaluation env of a D4RL kitchen task (mujoco 4 patched).

    Args:
        tasks: the target tasks, or a dataset name / id whose tasks :func:`kitchen_tasks_for`
            knows (``"mixed"``, ``"D4RL/kitchen/partial-v2"``).

    Keyword Args:
        max_episode_steps: the time limit (D4RL: 280).
        seed: one ``reset(seed=seed)`` and the action space's seed.
        **kwargs: forwarded to ``gym.make`` (e.g. ``remove_task_when_completed=False`` for data in
            Minari's recording mode, ``render_mode``).

    Returns:
        a ``gymnasium.Env``: Dict observations ``observation`` ``[59]`` (robot qpos 9, qvel 9, objects'
        qpos 21, qvel 20), ``achieved_goal`` / ``desired_goal`` Dicts ``{task: [d_task]}``; actions
        ``[9]`` joint velocities in ``[-1, 1]``; reward +1 per target task on its first completion.
    """
    _register()
    patch_mujoco_joint_types()
    if isinstance(tasks, str):
        tasks = KITCHEN_TASKS[tasks] if tasks in KITCHEN_TASKS else kitchen_tasks_for(tasks)
    env = gym.make(KITCHEN_ENV_ID, tasks_to_complete=list(tasks), max_episode_steps=max_episode_steps, **kwargs)
    if seed is not None:
        env.reset(seed=seed)
        env.action_space.seed(seed)
    return env


def make_kitchen_torchrl_env(tasks: Sequence[str] | str = "mixed", *, max_episode_steps: int = KITCHEN_HORIZON,
                             seed: int | None = None, device=None, **kwargs):
    """The TorchRL version of :func:`make_kitchen_env`, as the evaluation code uses it.

    Returns:
        a ``TransformedEnv`` over ``GymWrapper`` whose ``observation`` is the float32 vector of
        :mod:`torchrl_lpt.data.flatten` (``observation`` 59, then ``achieved_goal`` and
        ``desired_goal``, tasks sorted by name: 83 values for four D4RL tasks), the same vector
        the kitchen datasets are read into; ``action`` float32 ``[9]``.
    """
    from torchrl.envs import GymWrapper, TransformedEnv

    from ..data.flatten import flatten_transform

    env = make_kitchen_env(tasks, max_episode_steps=max_episode_steps, seed=seed, **kwargs)
    return TransformedEnv(GymWrapper(env, device=device), flatten_transform(env.observation_space))
