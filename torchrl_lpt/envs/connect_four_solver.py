"""Moved to :mod:`torchrl_lpt.envs.connect_four.solver`; this old import path is that very module."""
import importlib
import sys

sys.modules[__name__] = importlib.import_module("torchrl_lpt.envs.connect_four.solver")
