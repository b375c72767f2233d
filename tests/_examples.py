"""Import an ``examples/*.py`` or ``experiments/*.py`` script as a module (scripts, not a package)."""
import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load_example(name: str, folder: str = "examples"):
    """``FOLDER/NAME.py`` (``examples`` or ``experiments``) as the module ``NAME`` (registered in ``sys.modules``)."""
    spec = importlib.util.spec_from_file_location(name, ROOT / folder / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module
