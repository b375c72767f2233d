"""One measurement in a fresh process: ``python -m benchmarks.worker TASK '<json spec>'``.

Prints the result as one JSON line (last line of stdout). Used by :func:`benchmarks.common.run_isolated`.
"""
from __future__ import annotations

import json
import sys

from .common import TASKS, run_task, setup


def main(argv: list[str]) -> None:
    task, spec = argv[0], json.loads(argv[1])
    if task not in TASKS:
        raise SystemExit(f"unknown task {task!r}; expected one of {sorted(TASKS)}")
    setup(spec.get("threads", 1), spec.get("tune_malloc", True))
    print(json.dumps(run_task(task, spec)))


if __name__ == "__main__":
    main(sys.argv[1:])
