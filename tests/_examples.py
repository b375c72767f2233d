"""Import an ``examples/*.py`` or ``experiments/*.py`` script as a module (scripts, not a package), and the
example's tiny configuration shared by its test files."""
import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HAS_TRANSFORMERS = importlib.util.find_spec("transformers") is not None


def load_example(name: str, folder: str = "examples"):
    """``FOLDER/NAME.py`` (``examples`` or ``experiments``) as the module ``NAME`` (registered in ``sys.modules``)."""
    spec = importlib.util.spec_from_file_location(name, ROOT / folder / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


# examples/lpt_d4rl.py in a tiny configuration (tests/examples/test_example*.py)
def tiny_args(root, out, *extra):
    args = ["--dataset", "maze2d-umaze", "--dataset-steps", "1500", "--ref-episodes", "2", "--root", str(root),
            "--out", str(out), "--steps", "4", "--eval-episodes", "2", "--n-envs", "2", "--logger", "csv",
            "hidden=16", "n_heads=2", "latent_dim=8", "unet_dim=8", "unet_dim_mults=[1,2]", "batch_size=4",
            "max_episode_steps=20",
            "dt.train_steps=3", "dt.hidden=16", "dt.n_layers=1", "bc.train_steps=3", "bc.hidden=16", *extra]
    args += ["--baseline", "bc"]
    if HAS_TRANSFORMERS:
        args += ["--baseline", "dt", "--baseline", "dt-rtg"]
    return args


def no_baselines(args):
    """``args`` without its ``--baseline NAME`` pairs."""
    out, skip = [], False
    for a in args:
        if skip:
            skip = False
        elif a == "--baseline":
            skip = True
        else:
            out.append(a)
    return out
