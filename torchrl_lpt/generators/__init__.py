"""Dataset generators, looked up by name: they roll out policies in :mod:`torchrl_lpt.envs` and write
Minari datasets through :mod:`torchrl_lpt.data` (generators -> envs -> data, never back).

:data:`GENERATORS` (the name table, :mod:`torchrl_lpt.data.catalog`) maps a generator name to the module
path implementing it, imported on first use. A generator module exposes
``generate(name, *, steps=None, root=None, seed=0, force=False, **kwargs) -> pathlib.Path``
and ``DEFAULT_STEPS`` (``{name: steps}``); see docs/contracts.md.
"""
from __future__ import annotations

import importlib
from types import ModuleType

from ..data.catalog import GENERATORS
from .scoring import average_return, reference_scores

__all__ = ["GENERATORS", "get_generator", "average_return", "reference_scores"]


def get_generator(name: str) -> ModuleType:
    """Import and return the module of generator ``name``.

    Raises:
        KeyError: ``name`` is not registered (the message lists those that are).
        ModuleNotFoundError: the registered module is not there yet.
    """
    if name not in GENERATORS:
        raise KeyError(f"unknown generator {name!r}; available: {sorted(GENERATORS)}")
    module = GENERATORS[name]
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as err:
        if err.name != module:
            raise
        raise ModuleNotFoundError(
            f"generator {name!r} is registered as {module!r}, but that module does not exist (yet) in this "
            "installation", name=module,
        ) from None

