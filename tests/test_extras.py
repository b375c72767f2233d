"""The core works without the extras (plots, connect-four, dt), and a feature used without its extra names it.

Each check runs in a fresh interpreter whose import system refuses matplotlib, scikit-learn, numba and
transformers, as on a machine with only the core install (``pip install torchrl_lpt``).
"""
import subprocess
import sys
import textwrap
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
BLOCKER = textwrap.dedent("""
    import sys
    BLOCKED = {"matplotlib", "sklearn", "numba", "transformers"}
    # what an uninstalled package looks like: `import x` raises ModuleNotFoundError, find_spec("x") is None
    sys.modules.update(dict.fromkeys(BLOCKED))
""")


def run_without_extras(code: str, tmp_path) -> str:
    proc = subprocess.run([sys.executable, "-c", BLOCKER + textwrap.dedent(code)], capture_output=True, text=True,
                          cwd=ROOT, env={"PYTHONPATH": str(ROOT), "MINARI_DATASETS_PATH": str(tmp_path),
                                         "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc.stdout


def test_the_blocker_blocks(tmp_path):
    out = run_without_extras("""
        for name in sorted(BLOCKED):
            try:
                __import__(name)
            except ImportError:
                print("blocked", name)
    """, tmp_path)
    assert out.split("\n")[:-1] == [f"blocked {n}" for n in ("matplotlib", "numba", "sklearn", "transformers")]
    out = run_without_extras("import importlib.util; print(importlib.util.find_spec('numba'))", tmp_path)
    assert out == "None\n"


def test_the_core_runs_without_the_extras(tmp_path):
    """maze2d data generated and read, a loss step, an actor acting in the maze, BC: no extra loaded."""
    out = run_without_extras("""
        import torch
        import torchrl_lpt
        from torchrl_lpt import LPTLoss, LPTActor
        from torchrl_lpt.data import TrajectoryDataset
        from torchrl_lpt.envs import make_pointmaze_torchrl_env
        from torchrl_lpt.eval import evaluate
        from torchrl_lpt.factory import build_loss, dataset_spec, make_actor
        from torchrl_lpt.generators import maze2d, locomotion  # noqa: F401
        from torchrl_lpt.presets import get_preset
        from torchrl_lpt.baselines.bc import BCConfig, train_bc
        import torchrl_lpt.train, torchrl_lpt.diagnostics, torchrl_lpt.plots  # noqa: F401

        torch.manual_seed(0)
        maze2d.generate("maze2d-umaze", steps=400, ref_episodes=1, progress=False)
        ds = TrajectoryDataset.from_minari("torchrl_lpt/maze2d-umaze-v0")
        cfg = get_preset("maze2d-umaze", hidden=16, n_heads=2, latent_dim=8, batch_size=2, langevin_steps=2,
                         prior="mlp", plan_langevin_steps=2)
        loss = build_loss(dataset_spec(ds), cfg)
        rb = ds.replay_buffer(2, latent_shape=loss.latent_shape)
        out = loss(rb.sample())
        (out["loss_action"] + out["loss_return"]).backward()
        actor = make_actor(loss, cfg, target_return=1.0)
        scores = evaluate(actor, lambda: make_pointmaze_torchrl_env("maze2d-umaze"), episodes=1, n_envs=1,
                          max_steps=5, parallel=False)
        bc = train_bc(ds, BCConfig(), steps=2, progress=False)
        print("ok", len(ds) > 0, bool(torch.isfinite(out["loss_action"])))
        print("loaded", sorted(m for m, mod in sys.modules.items() if m.split(".")[0] in BLOCKED and mod))
    """, tmp_path)
    assert "ok True True\nloaded []\n" in out, out


FEATURES = [  # (code, the extra it needs)
    ("from torchrl_lpt import plots; plots.learning_curve([{'step': 1, 'train/loss_action': 1.0}], 'a.png')",
     "plots"),
    ("from torchrl_lpt import plots; plots.latent_tsne(*[torch.zeros(4, 2)] * 4, 'a.png')", "plots"),
    ("from torchrl_lpt.envs import ConnectFourEnv; ConnectFourEnv()", "connect-four"),
    ("import torchrl_lpt.envs.connect_four.solver", "connect-four"),
    ("from torchrl_lpt.generators import get_generator; get_generator('connect-four')", "connect-four"),
    ("from torchrl_lpt.baselines.dt import DTConfig, DTNet; DTNet(3, 2, DTConfig(), obs_loc=torch.zeros(3), "
     "obs_scale=torch.ones(3), return_scale=1.0)", "dt"),
]


def test_a_feature_without_its_extra_names_it_and_the_default_job_checks_before_any_work(tmp_path):
    """Each feature, tried in turn in one interpreter without the extras (a failed import leaves nothing
    cached, so each try starts as in a fresh one), names its extra; the default job asks for the plots
    extra before any work. One interpreter: each start imports torch and torchrl (~10 s of CPU)."""
    tries = "".join(f"""
        print("try", {i})
        try:
            {code}
        except ImportError as err:
            print(err)
    """ for i, (code, _) in enumerate(FEATURES))
    out = run_without_extras("""
        import torch
    """ + tries + """
        print("try job")
        sys.path.insert(0, "tests")
        from _examples import load_example
        example = load_example("lpt_d4rl")
        assert example.parse_args(["--no-plots"]).no_plots  # no figures: no extra needed
        import contextlib, io
        stderr = io.StringIO()
        try:
            with contextlib.redirect_stderr(stderr):
                example.parse_args([])
        except SystemExit as exit:
            print("exit", exit.code, stderr.getvalue())
    """, tmp_path)
    parts = out.split("try ")[1:]
    assert len(parts) == len(FEATURES) + 1, out
    for (code, extra), part in zip(FEATURES, parts):
        assert f'pip install "torchrl_lpt[{extra}]"' in part, (code, part)
    job = parts[-1]
    assert job.startswith("job\nexit 2") and 'pip install "torchrl_lpt[plots]"' in job and "--no-plots" in job, job


def test_the_extras_are_declared_as_the_code_names_them():
    import tomllib

    from torchrl_lpt._extras import EXTRAS

    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    core = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    pip_names = {"sklearn": "scikit-learn"}
    for extra, modules in EXTRAS.items():
        declared = {r.split(">")[0].split("=")[0].split("<")[0] for r in extras[extra]}
        assert {pip_names.get(m, m) for m in modules} == declared, extra
    assert not any(r.startswith(("matplotlib", "scikit-learn", "numba", "transformers")) for r in core)
