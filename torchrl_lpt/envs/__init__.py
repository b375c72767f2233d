"""Envs no package ships, as TorchRL envs (imported on first use: each pulls in its own dependencies).

* :func:`make_pointmaze_torchrl_env` -- the maze2d tasks on gymnasium-robotics' PointMaze,
  flattened observations (:mod:`~torchrl_lpt.envs.pointmaze`); :func:`make_pointmaze_env`
  is the gymnasium env under it.
* :func:`make_kitchen_torchrl_env` -- D4RL's Franka Kitchen tasks on gymnasium-robotics'
  ``FrankaKitchen-v1``, flattened observations, runnable under mujoco 4
  (:mod:`~torchrl_lpt.envs.kitchen`: :func:`patch_mujoco_joint_types` is the fix);
  :func:`make_kitchen_env` is the gymnasium env under it.
* :class:`AntGoalEnv` -- the goal-reaching Ant behind AntMaze data (:mod:`~torchrl_lpt.envs.antgoal`,
  registered as ``torchrl_lpt/AntGoal-v0``).
* :class:`ConnectFourEnv` -- Connect Four against ESPER's stochastic opponent
  (:mod:`~torchrl_lpt.envs.connect_four`: env, solver, policies).
"""
import importlib

__all__ = ["make_pointmaze_torchrl_env", "make_pointmaze_env", "make_kitchen_torchrl_env", "make_kitchen_env",
           "patch_mujoco_joint_types", "AntGoalEnv", "ConnectFourEnv"]

_WHERE = {"make_pointmaze_torchrl_env": "pointmaze", "make_pointmaze_env": "pointmaze",
          "make_kitchen_torchrl_env": "kitchen", "make_kitchen_env": "kitchen", "patch_mujoco_joint_types": "kitchen",
          "AntGoalEnv": "antgoal", "ConnectFourEnv": "connect_four"}


def __getattr__(name: str):
    if name in _WHERE:
        return getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
