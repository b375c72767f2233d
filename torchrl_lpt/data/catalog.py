"""The datasets this package can generate locally, by name: ``{generator name: module path}``.

Only names and dotted paths live here (no import of a generator), so that the
data layer's errors can say which datasets ``python -m torchrl_lpt.data generate
NAME`` would make without depending on :mod:`torchrl_lpt.generators` (which sits
above ``data`` and ``envs``). :func:`torchrl_lpt.generators.get_generator`
imports the module on first use. Adding a generator: write the module under
``torchrl_lpt/generators/`` and add its name(s) here (docs/architecture.md).
"""
from __future__ import annotations

__all__ = ["GENERATORS"]

GENERATORS: dict[str, str] = {
    "maze2d-umaze": "torchrl_lpt.generators.maze2d",
    "maze2d-medium": "torchrl_lpt.generators.maze2d",
    "maze2d-large": "torchrl_lpt.generators.maze2d",
    "maze2d-umaze-stitch": "torchrl_lpt.generators.maze2d",
    "maze2d-medium-stitch": "torchrl_lpt.generators.maze2d",
    "connect-four": "torchrl_lpt.generators.connect_four",
    "antmaze-umaze": "torchrl_lpt.generators.antmaze",
    "antmaze-umaze-diverse": "torchrl_lpt.generators.antmaze",
    **{f"{env}-{kind}": "torchrl_lpt.generators.locomotion"
       for env in ("hopper", "walker2d", "halfcheetah") for kind in ("medium", "medium-replay")},
}
