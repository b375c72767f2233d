"""A checkpoint someone shares cannot run code: every loader opens files with ``torch.load(weights_only=True)``
(``torchrl_lpt.serialization.safe_load``), refuses one that needs full pickle with an error naming the file
and the convert command, and our own files (tensors and plain data) load with plain ``weights_only=True``."""
import enum
import os
import pickle
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_lpt.baselines.dt import load_dt
from torchrl_lpt.checkpoint import load_checkpoint, main as checkpoint_cli, read_checkpoint
from torchrl_lpt.data import Episode, TrajectoryDataset
from torchrl_lpt.data.sampling import LengthProportionalSampler
from torchrl_lpt.generators import sac
from torchrl_lpt.presets import get_preset
from torchrl_lpt.serialization import UnsafeCheckpointError, atomic_save, convert_checkpoint, safe_load, to_plain
from torchrl_lpt.train import train

ROOT = Path(__file__).resolve().parents[2]
CFG = get_preset("maze2d-umaze", hidden=16, n_heads=2, latent_dim=8, batch_size=2, langevin_steps=2, prior="mlp")
REFUSED = r"was not opened: it holds objects other than tensors and plain data .*older torchrl_lpt version.*" \
          r"python -m torchrl_lpt\.checkpoint convert .* --trust-checkpoint"


class Payload:
    """What a malicious file carries: unpickling it runs ``touch MARKER``."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {shlex.quote(str(self.marker))}",)


@pytest.fixture
def marker(tmp_path):
    return tmp_path / "payload-ran"


def toy() -> TrajectoryDataset:
    rng = np.random.default_rng(0)
    episodes = []
    for n, y in zip((5, 6, 7, 8), range(4)):
        reward = np.zeros(n)
        reward[-1] = y
        episodes.append(Episode(rng.normal(size=(n, 3)).astype(np.float32),
                                rng.uniform(-1, 1, (n, 2)).astype(np.float32), reward))
    return TrajectoryDataset.from_episodes(episodes, source="toy")


def malicious(path: Path, state: dict) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(state, path)
    return path


# ------------------------------------------------------------------ the payload is live, conversion is opt-in
def test_the_payload_runs_only_when_the_user_trusts_the_file(tmp_path, marker):
    evil = malicious(tmp_path / "evil.pt", {"model": Payload(marker)})
    with pytest.raises(PermissionError, match=r"evil.pt needs full pickle.*--trust-checkpoint"):
        convert_checkpoint(evil, tmp_path / "new.pt")
    assert checkpoint_cli(["convert", str(evil), str(tmp_path / "new.pt")]) == 2
    assert not marker.exists() and not (tmp_path / "new.pt").exists()
    convert_checkpoint(evil, tmp_path / "new.pt", trust_checkpoint=True)  # full pickle: the payload runs
    assert marker.exists()  # so the test's payload is real, and every other test proves it did not run


# ------------------------------------------------------------------ every entry point refuses, runs nothing
@pytest.mark.parametrize("open_it", [
    pytest.param(lambda p: read_checkpoint(p), id="read_checkpoint"),
    pytest.param(lambda p: read_checkpoint(p, resume=True), id="read_checkpoint-resume"),
    pytest.param(load_checkpoint, id="load_checkpoint"),
    pytest.param(lambda p: train(toy(), CFG, steps=2, checkpoint=p, resume=True, progress=False), id="train-resume"),
    pytest.param(safe_load, id="safe_load"),
])
def test_lpt_checkpoint_entry_points_refuse_a_malicious_file(tmp_path, marker, open_it):
    evil = malicious(tmp_path / "checkpoint.pt", {"model": Payload(marker)})
    with pytest.raises(UnsafeCheckpointError, match=rf"{re.escape(str(evil))} {REFUSED}"):
        open_it(evil)
    assert not marker.exists()


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")  # torch's note on the raw pickle
@pytest.mark.parametrize("write", [
    pytest.param(lambda state, p: torch.save(state, p, _use_new_zipfile_serialization=False), id="legacy-torch"),
    pytest.param(lambda state, p: p.write_bytes(pickle.dumps(state)), id="raw-pickle"),
])
def test_other_pickle_formats_are_refused_too(tmp_path, marker, write):
    path = tmp_path / "checkpoint.pt"
    write({"model": Payload(marker)}, path)
    with pytest.raises(ValueError, match=re.escape(str(path))):
        read_checkpoint(path)
    assert not marker.exists()


def test_diagnostics_cli_refuses_a_malicious_checkpoint(tmp_path, marker):
    evil = malicious(tmp_path / "checkpoint.pt", {"model": Payload(marker)})
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]))
    proc = subprocess.run([sys.executable, "-m", "torchrl_lpt.diagnostics", str(evil)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert f"error: {evil} was not opened" in proc.stderr and "--trust-checkpoint" in proc.stderr
    assert not marker.exists()


def test_the_example_resume_refuses_a_malicious_checkpoint(tmp_path, marker):
    pytest.importorskip("gymnasium_robotics")
    from _examples import load_example

    example = load_example("lpt_d4rl")
    run = tmp_path / "run"
    evil = malicious(run / "seed0" / "checkpoint.pt", {"model": Payload(marker)})
    args = ["--dataset", "maze2d-umaze", "--dataset-steps", "1500", "--ref-episodes", "2",
            "--root", str(tmp_path / "minari"), "--out", str(run), "--steps", "4", "--eval-episodes", "2",
            "--n-envs", "2", "--logger", "csv", "--no-plots", "--resume", "hidden=16", "n_heads=2", "latent_dim=8",
            "batch_size=4", "max_episode_steps=20"]
    with pytest.raises(UnsafeCheckpointError, match=rf"{re.escape(str(evil))} {REFUSED}"):
        example.main(args)
    assert not marker.exists()


def test_dt_loader_refuses_a_malicious_file(tmp_path, marker):
    evil = malicious(tmp_path / "dt.pt", {"actor": Payload(marker), "config": {}, "obs_dim": 2, "action_dim": 1})
    with pytest.raises(UnsafeCheckpointError, match=rf"{re.escape(str(evil))} {REFUSED}"):
        load_dt(evil)
    assert not marker.exists()


def test_sac_resume_and_snapshots_refuse_a_malicious_file(tmp_path, marker):
    out = tmp_path / "run"
    evil = malicious(out / "checkpoint.pt", {"config": Payload(marker), "loss": {}})
    with pytest.raises(UnsafeCheckpointError, match=rf"{re.escape(str(evil))} {REFUSED}"):
        sac.train(sac.SACConfig(env_id="Pendulum-v1"), out, resume=True, progress=False, log=lambda _: None)
    snap = malicious(tmp_path / "step_0000000.pt", {"format": "torchrl_lpt.sac_actor/1", "weights": Payload(marker)})
    with pytest.raises(UnsafeCheckpointError, match=rf"{re.escape(str(snap))} {REFUSED}"):
        sac.load_snapshot(snap)
    assert not marker.exists()


def test_the_sampler_weights_file_refuses_a_malicious_file(tmp_path, marker):
    malicious(tmp_path / "length_proportional_weights.pt", {"weights": Payload(marker)})
    with pytest.raises(UnsafeCheckpointError, match=REFUSED):
        LengthProportionalSampler(torch.ones(3)).loads(tmp_path)
    assert not marker.exists()


def test_a_memmap_dataset_with_a_pickled_field_is_refused(tmp_path, marker):
    # a dataset on disk someone shares (docs/scaling.md): tensordict would unpickle a non-tensor field
    import shutil

    from torchrl_lpt.data import TrajectoryDataset
    from torchrl_lpt.data.memmap import save_memmap

    path = save_memmap(toy(), tmp_path / "data")
    rows = TensorDict.load_memmap(path / "trajectories").clone()
    rows.set_non_tensor("note", Payload(marker))  # written as trajectories/note/pickle.pkl
    shutil.rmtree(path / "trajectories")
    rows.memmap_(path / "trajectories")
    with pytest.raises(ValueError, match=rf"{re.escape(str(path))} was not opened: .* holds a pickled non-tensor"):
        TrajectoryDataset.from_memmap(path)
    assert not marker.exists()


def test_a_class_a_library_allow_listed_for_everyone_is_refused(tmp_path):
    # tensordict registers TensorDict with torch's safe globals; our files never hold one
    path = tmp_path / "checkpoint.pt"
    torch.save({"model": TensorDict({"w": torch.zeros(2)}, batch_size=[])}, path)
    with pytest.raises(UnsafeCheckpointError, match=r"\['model'\]: a tensordict\._td\.TensorDict"):
        read_checkpoint(path)


# ------------------------------------------------------------------ our own files are plain data
def test_a_training_checkpoint_loads_with_plain_weights_only(tmp_path):
    ckpt = tmp_path / "checkpoint.pt"
    train(toy(), CFG, steps=2, checkpoint=ckpt, progress=False)
    state = torch.load(ckpt, weights_only=True)
    assert state["step"] == 2 and set(state["chains"]) == {"z0_chain", "z0_chain_valid"}
    loss, cfg, _ = load_checkpoint(ckpt)
    assert cfg == CFG and all(torch.equal(v, state["model"][k]) for k, v in loss.state_dict().items())


class Kind(enum.Enum):
    A = "a"


def test_writes_are_made_plain_or_refused(tmp_path):
    state = {"spec": {"obs_loc": np.zeros(3, np.float32), "n": np.int64(4), "source": Path("data/x"), "kind": Kind.A},
             "rng": np.random.get_state(), "rows": TensorDict({"a": torch.ones(2, 1)}, batch_size=[2]),
             "history": [{"step": 1, "score": np.float64(0.5)}], "shape": (2, 3)}
    path = atomic_save(state, tmp_path / "plain.pt")
    back = torch.load(path, weights_only=True)
    assert back["spec"]["obs_loc"].dtype == torch.float32 and back["spec"]["n"] == 4 and type(back["spec"]["n"]) is int
    assert back["spec"]["source"] == "data/x" and back["spec"]["kind"] == "a" and back["shape"] == (2, 3)
    assert back["rng"][0] == "MT19937" and back["rng"][1].dtype == torch.uint32  # numpy's key array, a tensor
    assert type(back["rows"]) is dict and torch.equal(back["rows"]["a"], torch.ones(2, 1))
    assert type(back["history"][0]["score"]) is float
    refused = r"cannot write state\['extra'\]\['fn'\] to a checkpoint: it is a builtins\.function"
    with pytest.raises(TypeError, match=refused):
        atomic_save({"extra": {"fn": lambda: 0}}, tmp_path / "bad.pt")
    assert not (tmp_path / "bad.pt").exists()
    sd = torch.nn.Linear(2, 2).state_dict()
    assert to_plain(sd) is sd  # nothing to change: the state dict (and its _metadata) as it was


# ------------------------------------------------------------------ older files: refused, then converted on request
def test_an_older_checkpoint_is_refused_then_converted_on_request(tmp_path):
    ckpt = tmp_path / "checkpoint.pt"
    train(toy(), CFG, steps=2, checkpoint=ckpt, progress=False)
    state = safe_load(ckpt)
    old = tmp_path / "old.pt"  # as an older writer could have left it: numpy arrays and a path in the spec
    torch.save(state | {"spec": state["spec"] | {"obs_loc": state["spec"]["obs_loc"].numpy(),
                                                 "data_path": Path("x")}}, old)
    with pytest.raises(UnsafeCheckpointError, match=rf"{re.escape(str(old))} {REFUSED}") as err:
        load_checkpoint(old)
    assert f"python -m torchrl_lpt.checkpoint convert {old} {tmp_path / 'old-safe.pt'} --trust-checkpoint" \
        in str(err.value)  # the command to run, with a name for the safe copy
    new = tmp_path / "new.pt"
    assert checkpoint_cli(["convert", str(old), str(new), "--trust-checkpoint"]) == 0
    loss, _, converted = load_checkpoint(new)
    torch.testing.assert_close(converted["spec"]["obs_loc"], state["spec"]["obs_loc"], rtol=0, atol=0)
    assert converted["spec"]["data_path"] == "x"
    assert all(torch.equal(v, state["model"][k]) for k, v in loss.state_dict().items())


def test_an_older_sac_checkpoint_converts_and_resumes(tmp_path):
    out = tmp_path / "run"
    cfg = sac.SACConfig(env_id="Pendulum-v1", total_steps=400, init_random_steps=200, frames_per_batch=200,
                        eval_every=400, eval_episodes=1, hidden=(16, 16), batch_size=32, buffer_size=1000,
                        updates_per_step=0.1)
    sac.train(cfg, out, progress=False, log=lambda _: None)
    state = safe_load(out / "checkpoint.pt")
    buffer = TensorDict(state["buffer"]["data"]).auto_batch_size_(batch_dims=1)
    rng = tuple(v.numpy() if isinstance(v, torch.Tensor) else v for v in state["rng"]["numpy"])
    # the format before #33: the buffer a TensorDict, numpy's RNG key an ndarray (both need full pickle)
    torch.save(state | {"buffer": state["buffer"] | {"data": buffer}, "rng": state["rng"] | {"numpy": rng}},
               out / "checkpoint.pt")
    with pytest.raises(UnsafeCheckpointError, match=REFUSED):
        sac.train(cfg, out, resume=True, progress=False, log=lambda _: None)
    convert_checkpoint(out / "checkpoint.pt", out / "checkpoint.pt", trust_checkpoint=True)
    summary = sac.train(cfg, out, resume=True, progress=False, log=lambda _: None)  # no budget left: restores, stops
    assert summary["env_steps"] == 400 and summary["stopped"] == "budget"
    resaved = torch.load(out / "checkpoint.pt", weights_only=True)
    assert torch.equal(resaved["buffer"]["data"]["observation"], buffer["observation"])


def test_replace_dir_swaps_a_folder_in_and_leaves_no_trash(tmp_path):
    from torchrl_lpt.serialization import replace_dir

    old, new = tmp_path / "dest", tmp_path / ".staging"
    old.mkdir(), new.mkdir()
    (old / "a.txt").write_text("old"), (new / "b.txt").write_text("new")
    assert replace_dir(new, old) == old
    assert sorted(p.name for p in old.iterdir()) == ["b.txt"] and not new.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dest"]  # the old folder is gone, no trash left
    fresh = tmp_path / ".again"
    fresh.mkdir()
    replace_dir(fresh, tmp_path / "elsewhere")  # no dest yet: a plain move
    assert (tmp_path / "elsewhere").is_dir() and not fresh.exists()
