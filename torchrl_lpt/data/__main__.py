"""Command line: ``python -m torchrl_lpt.data {generate,info,list} ...``.

    python -m torchrl_lpt.data generate maze2d-medium [--steps N] [--root DIR] [--seed S] [--force]
    python -m torchrl_lpt.data info torchrl_lpt/maze2d-medium-v0 [--root DIR]
    python -m torchrl_lpt.data list [--root DIR]

An entry point, not a library module: ``generate`` is the one place under ``data/`` that reaches up to
:mod:`torchrl_lpt.generators` (generators write through ``data``, so nothing imported by the library
does).
"""
from __future__ import annotations

import argparse
import json
import sys

from . import minari_io
from .readers.minari import dataset_summary, format_summary
from ..generators import GENERATORS, get_generator


class _Parser(argparse.ArgumentParser):
    """Usage errors in one line (``PROG: error: ...``, exit 2) instead of the usage block."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _int_at_least(low: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
        return value

    return parse


def _generate(args) -> int:
    try:
        module = get_generator(args.name)
    except KeyError as err:
        guess = minari_io.closest(args.name, GENERATORS)
        print(f"error: {err.args[0]}" + (f"; did you mean {guess!r}?" if guess else ""), file=sys.stderr)
        return 2
    except ModuleNotFoundError as err:
        print(f"error: {err.args[0]}", file=sys.stderr)
        return 2
    try:
        path = module.generate(args.name, steps=args.steps, root=args.root, seed=args.seed, force=args.force)
    except FileNotFoundError as err:  # e.g. a locomotion env whose behaviour policies are not shipped yet
        print(f"error: {err}", file=sys.stderr)
        return 2
    dataset_id = path.relative_to(minari_io.resolve_root(args.root)).as_posix()
    print(format_summary(dataset_summary(dataset_id, args.root)))
    return 0


def _info(args) -> int:
    try:
        summary = dataset_summary(args.dataset_id, args.root)
    except (FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(format_summary(summary))
    if summary["generator"]:
        print("  generator settings: " + json.dumps(summary["generator"], default=str))
    return 0


def _list(args) -> int:
    print(f"{minari_io.resolve_root(args.root)}:")
    for dataset_id in minari_io.list_datasets(args.root):
        print(f"  {dataset_id}")
    return 0


def main(argv=None) -> int:
    parser = _Parser(prog="python -m torchrl_lpt.data", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    gen = sub.add_parser("generate", help="generate a dataset (reused if it exists, unless --force)")
    gen.add_argument("name", help=f"generator: {', '.join(sorted(GENERATORS))}")
    gen.add_argument("--steps", type=_int_at_least(1), default=None,
                     help="transitions, >= 1 (default: the generator's full size)")
    gen.add_argument("--seed", type=_int_at_least(0), default=0)
    gen.add_argument("--force", action="store_true", help="regenerate even if the dataset exists")
    info = sub.add_parser("info", help="size, trajectory count and return statistics of a stored dataset")
    info.add_argument("dataset_id")
    listing = sub.add_parser("list", help="datasets stored under the root")
    for p in (gen, info, listing):
        p.add_argument("--root", default=None, help="Minari root (default $MINARI_DATASETS_PATH or ~/.minari/datasets)")
    args = parser.parse_args(argv)
    return {"generate": _generate, "info": _info, "list": _list}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
