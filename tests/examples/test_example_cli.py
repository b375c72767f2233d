"""examples/lpt_d4rl.py as a command: a --help that answers at once, input errors before any work, SIGTERM."""
import os
import re
import signal
import subprocess
import sys
import threading
import time

import pytest
import torch
from _examples import ROOT, load_example

pytest.importorskip("gymnasium_robotics")

example = load_example("lpt_d4rl")
ENV = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))  # this checkout's package, not an installed one
TINY = ["--dataset-steps", "1500", "--ref-episodes", "2", "--eval-episodes", "2", "--n-envs", "2", "--no-plots",
        "hidden=16", "n_heads=2", "latent_dim=8", "batch_size=4", "max_episode_steps=20"]


def test_help_imports_neither_torch_nor_torchrl():
    code = ("import runpy, sys\nsys.argv = ['lpt_d4rl.py', '--help']\ntry:\n"
            "    runpy.run_path('examples/lpt_d4rl.py', run_name='__main__')\nexcept SystemExit:\n    pass\n"
            "print('HEAVY', sorted(m for m in ('torch', 'torchrl', 'tensordict', 'numpy') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=60)
    assert out.stdout.strip().endswith("HEAVY []"), out.stdout[-300:] + out.stderr


def test_help_explains_every_flag_once_without_markup(capsys):
    with pytest.raises(SystemExit):
        example.parse_args(["--help"])
    text = capsys.readouterr().out
    assert text.count("Train the Latent Plan Transformer") == 1  # the description, once
    assert "``" not in text and ":class:" not in text and ":data:" not in text  # no Sphinx markup
    for action in example.build_parser()._actions:
        assert action.help, action.option_strings  # every flag says what it does
    assert "--list-overrides" in text and "kill PID" in text


def test_list_overrides_prints_every_key_with_its_value(capsys):
    from dataclasses import fields

    from torchrl_lpt.config import LPTConfig

    assert example.main(["--list-overrides", "--no-plots", "hidden=32", "--baseline", "bc"]) is None
    text = capsys.readouterr().out
    assert "preset maze2d-umaze, --profile small" in text and "  hidden=32\n" in text
    assert all(f"  {f.name}=" in text for f in fields(LPTConfig)) and "  bc.train_steps=2000" in text
    # what is not the recommended LPT says so: the paper's fields, experimental values, the experimental section
    assert "  latent_init='default'  # paper: " in text
    assert "  plan_init='chain'  # experimental value: 'posteriors'" in text
    section = text.split("experimental, kept for study")[1].split("--baseline")[0]
    assert [line.split("=")[0].strip() for line in section.splitlines()[1:] if "=" in line] == [
        "plan_bank", "plan_bank_k", "plan_bank_start_k"]


@pytest.mark.parametrize("extra, expected", [
    (["--target-return", "1e9"], r"--target-return 1e\+09 is far outside the returns of torchrl_lpt/maze2d-umaze-v0: "
                                 r"they run from \S+ to \S+ \(mean \S+, std \S+\), and this model plans for targets in "
                                 r"\[-10000, 10000\] only"),
    (["hiddn=3"], "unknown LPTConfig field 'hiddn'"),
])
def test_input_errors_leave_no_run_folder(tmp_path, capsys, extra, expected):
    root, out = tmp_path / "minari", tmp_path / "run"
    assert example.cli(["--root", str(root), "--out", str(out), *TINY, *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("error: ") and re.search(expected, err), err
    if "--target-return" in extra:
        assert "return_scale" not in err and "return_loc" not in err  # the user's units, not the model's
    assert not out.exists()  # no run folder created, none left behind


def test_a_folder_that_holds_a_run_is_refused_before_the_data_is_read(tmp_path, capsys):
    root, out = tmp_path / "minari", tmp_path / "run"
    (out / "seed0").mkdir(parents=True)
    assert example.cli(["--root", str(root), "--out", str(out), *TINY, "--target-return", "1e9"]) == 2
    assert "already holds a run (seed0)" in capsys.readouterr().err
    assert not root.exists()  # nothing generated


def test_sigterm_during_training_saves_and_prints_the_resume_command(tmp_path):
    """``kill PID`` (a scheduler's stop; the only way to stop a job started with '&' from a script, whose SIGINT
    is ignored): exit 143, a checkpoint, the exact resume command."""
    argv = ["--root", str(tmp_path / "minari"), "--out", str(tmp_path / "run"), *TINY, "--steps", "100000",
            "--logger", "none"]
    proc = subprocess.Popen([sys.executable, "-u", "examples/lpt_d4rl.py", *argv], cwd=ROOT, env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    err = []
    reader = threading.Thread(target=lambda: err.extend(iter(lambda: proc.stderr.read(1), "")), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 240
        while not re.search(r"\| +[1-9]\d*/100000", "".join(err)):  # tqdm: at least one step done
            assert proc.poll() is None and time.monotonic() < deadline, "".join(err)[-2000:]
            time.sleep(0.2)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=120) == 143, "".join(err)[-2000:]
    finally:
        proc.kill()
    reader.join(timeout=10)
    text = "".join(err)
    assert "SIGTERM: saving a checkpoint after this step" in text and "Traceback" not in text
    step = torch.load(tmp_path / "run" / "seed0" / "checkpoint.pt", weights_only=False)["step"]
    assert 0 < step < 100000 and f"interrupted after step {step} of 100000" in text
    assert "stopped by SIGTERM" in text and "Continue with:\n  python examples/lpt_d4rl.py --resume " in text


def test_a_minari_pointmaze_dataset_with_its_own_maze_map_gets_the_maze_figure(tmp_path):
    """The maze figure comes from the dataset's env spec, so any PointMaze layout is drawn, not only ours."""
    import gymnasium as gym
    import gymnasium_robotics
    import numpy as np

    from torchrl_lpt import plots
    from torchrl_lpt.data import TrajectoryDataset
    from torchrl_lpt.data.minari_io import write_minari_dataset

    gym.register_envs(gymnasium_robotics)
    layout = [[1, 1, 1, 1, 1], [1, 0, 0, "g", 1], [1, 0, 1, 1, 1], [1, "r", 0, 0, 1], [1, 1, 1, 1, 1]]
    env = gym.make("PointMaze_UMaze-v3", maze_map=layout, max_episode_steps=8)
    episodes = []
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        observations, actions = [obs], []
        for _ in range(8):
            actions.append(env.action_space.sample())
            observations.append(env.step(actions[-1])[0])
        episodes.append({"observations": {k: np.stack([o[k] for o in observations]) for k in obs},
                         "actions": np.stack(actions), "rewards": np.arange(8) * 0.0 + seed,
                         "terminations": np.zeros(8, bool), "truncations": np.arange(8) == 7, "seed": seed})
    write_minari_dataset("me/umaze-custom-v0", episodes, root=tmp_path, observation_space=env.observation_space,
                         action_space=env.action_space, env_spec=env.spec, eval_env_spec=env.spec)
    dataset = TrajectoryDataset.from_minari("me/umaze-custom-v0", root=tmp_path)
    _, maze = example.env_factory(dataset, "me/umaze-custom-v0", tmp_path)
    assert [list(row) for row in maze.maze_map] == layout  # the dataset's own layout, from its env spec
    xy = [dataset.data["observation"][i, : int(dataset.lengths[i]), :2].numpy() for i in range(3)]
    assert plots.maze_trajectories(maze, xy, xy, tmp_path / "maze.png").stat().st_size > 1000
    # no preset name in the id: the env id picked it, and the run says so
    args = example.parse_args(["--dataset", "me/umaze-custom-v0", "--root", str(tmp_path), "--no-plots"])
    env_spec, _ = example.dataset_env_spec(args)
    cfg, _ = example.make_config(args, "me/umaze-custom-v0", env_spec)
    assert example.preset_reason(args, "me/umaze-custom-v0", env_spec, cfg) == (
        "preset maze2d-umaze: picked because the dataset's env id 'PointMaze_UMaze-v3' contains 'pointmaze_umaze' "
        "(choose another with --preset NAME)")
    args.preset = "generic"
    assert example.preset_reason(args, "me/umaze-custom-v0", env_spec, example.make_config(args, "x", env_spec)[0]) \
        == "preset generic: given by --preset"


def test_a_far_target_on_data_already_on_disk_is_refused_before_the_data_is_read(tmp_path, capsys, monkeypatch):
    from torchrl_lpt.data import TrajectoryDataset

    root = tmp_path / "minari"
    assert example.cli(["--root", str(root), "--out", str(tmp_path / "a"), *TINY, "--target-return", "1e9"]) == 2
    capsys.readouterr()  # the first run generated the data, then refused

    def no_read(*a, **k):
        raise AssertionError("the dataset was read")

    monkeypatch.setattr(TrajectoryDataset, "from_minari", no_read)
    assert example.cli(["--root", str(root), "--out", str(tmp_path / "b"), *TINY, "--target-return", "1e9"]) == 2
    assert "--target-return 1e+09 is far outside the returns of torchrl_lpt/maze2d-umaze-v0" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
