"""Envs no package ships, as TorchRL envs (imported on first use: each pulls in its own dependencies).

* :func:`make_pointmaze_torchrl_env` -- the maze2d tasks on gymnasium-robotics' PointMaze,
  flattened observations (:mod:`~torchrl_lpt.envs.pointmaze`); :func:`make_pointmaze_env`
  is the gymnasium env under it.
* :class:`ConnectFourEnv` -- Connect Four against ESPER's stochastic opponent
  (:mod:`~torchrl_lpt.envs.connect_four`: env, solver, policies).
"""
import importlib

__all__ = ["make_pointmaze_torchrl_env", "make_pointmaze_env", "ConnectFourEnv"]

_WHERE = {"make_pointmaze_torchrl_env": "pointmaze", "make_pointmaze_env": "pointmaze", "ConnectFourEnv": "connect_four"}


def __getattr__(name: str):
    if name in _WHERE:
        return getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
