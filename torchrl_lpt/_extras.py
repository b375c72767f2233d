"""The optional extras, in one place: what each adds, and the error for a feature used without it.

The core install (``pip install torchrl_lpt``) is the loss, the actor, the data pipeline and the
maze2d / locomotion generators. ``[plots]`` adds the figures (matplotlib, scikit-learn for the
t-SNE), ``[connect-four]`` the Connect Four env, solver and dataset (numba: the solver is compiled
with it and has no pure-Python path), ``[dt]`` the Decision Transformer baseline (transformers:
TorchRL's ``DTActor`` is GPT-2). Each of these modules is imported only where its feature is used.
"""
from __future__ import annotations

import importlib
from types import ModuleType

__all__ = ["EXTRAS", "require"]

# extra -> the import names of the packages it installs (pyproject.toml's [project.optional-dependencies])
EXTRAS = {"plots": ("matplotlib", "sklearn"), "connect-four": ("numba",), "dt": ("transformers",)}


def require(module: str, extra: str, feature: str) -> ModuleType:
    """Import ``module`` for ``feature``; without it, an ``ImportError`` naming the extra that installs it.

    Example:
        >>> numba = require("numba", "connect-four", "the Connect Four solver")  # doctest: +SKIP
    """
    if module.split(".")[0] not in EXTRAS[extra]:
        raise ValueError(f"{module!r} is not a package of the [{extra}] extra {EXTRAS[extra]}")
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise ImportError(f"{feature} needs {module.split('.')[0]!r}, an optional dependency: "
                          f'pip install "torchrl_lpt[{extra}]"') from err
