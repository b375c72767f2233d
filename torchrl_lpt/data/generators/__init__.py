"""Moved: the generators are :mod:`torchrl_lpt.generators` (they sit above ``data`` and ``envs``).

This alias keeps ``from torchrl_lpt.data.generators import GENERATORS, get_generator, maze2d`` working;
nothing in the library imports it, so importing :mod:`torchrl_lpt.data` still loads no generator.
"""
import importlib


def __getattr__(name: str):
    package = importlib.import_module("torchrl_lpt.generators")
    if hasattr(package, name):
        return getattr(package, name)
    try:  # a generator module: maze2d, locomotion, connect_four, sac
        return importlib.import_module(f"torchrl_lpt.generators.{name}")
    except ModuleNotFoundError:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
