"""Datasets on disk (memory-mapped rows): the same samples, chains and training as in memory; streaming writers."""
import json

import gymnasium as gym
import numpy as np
import pytest
import torch

from torchrl_lpt import write_back_chains
from torchrl_lpt.presets import get_preset
from torchrl_lpt.data import Episode, TrajectoryDataset, write_minari_dataset
from torchrl_lpt.data.memmap import json_value, minari_to_memmap, write_memmap
from torchrl_lpt.train import train

CFG = get_preset("maze2d-umaze", hidden=16, n_heads=2, latent_dim=8, batch_size=3, langevin_steps=2, prior="mlp")


def episodes(lengths=(5, 9, 3, 12, 7, 4, 8), seed=0, terminated=True):
    rng = np.random.default_rng(seed)
    return [Episode(rng.normal(size=(n, 3)).astype(np.float32), rng.uniform(-1, 1, (n, 2)).astype(np.float32),
                    rng.normal(size=n), terminated=(i % 2 == 0) if terminated else None,
                    final_observation=rng.normal(size=3).astype(np.float32)) for i, n in enumerate(lengths)]


def assert_same_dataset(a: TrajectoryDataset, b: TrajectoryDataset, exact_stats=True):
    assert sorted(a.data.keys()) == sorted(b.data.keys()) and a.data.shape == b.data.shape
    for k in a.data.keys():
        assert torch.equal(torch.as_tensor(a.data[k]), torch.as_tensor(b.data[k])), k
    tol = dict(rtol=0, atol=0) if exact_stats else dict(rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(a.obs_loc, b.obs_loc, **tol)
    torch.testing.assert_close(a.obs_scale, b.obs_scale, **tol)
    as_json = json.loads(json.dumps(a.metadata, default=json_value))  # the folder keeps metadata as JSON
    assert (a.return_loc, a.return_scale, a.n_actions, as_json) == (b.return_loc, b.return_scale, b.n_actions,
                                                                    b.metadata)


@pytest.mark.parametrize("sampler", ["uniform", "length"])
def test_disk_buffer_gives_the_same_samples_as_in_memory(tmp_path, sampler):
    mem = TrajectoryDataset.from_episodes(episodes(), source="toy")
    disk = mem.to_memmap(tmp_path / "toy", chunk=3)
    assert disk.on_disk and not mem.on_disk
    assert_same_dataset(mem, disk)
    batches = []
    for ds in (mem, disk):
        rb = ds.replay_buffer(4, sampler=sampler, latent_shape=(2, 8))
        torch.manual_seed(0)
        batches.append([rb.sample() for _ in range(6)])
    for a, b in zip(*batches):
        assert sorted(a.keys()) == sorted(b.keys())
        for k in a.keys():
            assert torch.equal(a[k], b[k]), k


def test_chains_write_back_into_a_disk_buffer_and_the_files_stay_as_written(tmp_path):
    disk = TrajectoryDataset.from_episodes(episodes(), source="toy").to_memmap(tmp_path / "toy")
    rb = disk.replay_buffer(4, latent_shape=(2, 8))
    sample = rb.sample()
    z0 = torch.randn(4, 2, 8)
    write_back_chains(rb, sample, z0)
    rows = rb.storage.get(sample["index"])
    assert rows["z0_chain_valid"].all()
    for i, row in zip(sample["index"].tolist(), rows["z0_chain"]):
        assert any(torch.equal(row, z) for z in z0[sample["index"] == i])
    again = TrajectoryDataset.from_memmap(tmp_path / "toy")  # the chains live in memory, not in the dataset folder
    assert "z0_chain" not in again.data.keys()


def test_training_on_disk_equals_training_in_memory(tmp_path):
    mem = TrajectoryDataset.from_episodes(episodes(), source="toy")
    disk = mem.to_memmap(tmp_path / "toy")
    a = train(mem, CFG, steps=3, seed=2, progress=False)
    b = train(disk, CFG, steps=3, seed=2, progress=False)
    for k, v in a.loss.state_dict().items():
        assert torch.equal(v, b.loss.state_dict()[k]), k
    assert torch.equal(a.chains()["z0_chain"], b.chains()["z0_chain"])


@pytest.mark.parametrize("terminated", [True, False])
def test_streaming_writer_equals_from_episodes(tmp_path, terminated):
    eps = episodes(terminated=terminated)
    mem = TrajectoryDataset.from_episodes(eps, source="toy", metadata={"note": np.float32(1.5)})
    reads = []

    def read():  # a fresh iterator per pass, as a reader of files would give
        reads.append(1)
        return iter(eps)

    path = write_memmap(tmp_path / "toy", read, source="toy", metadata={"note": np.float32(1.5)}, chunk=2)
    disk = TrajectoryDataset.from_memmap(path)
    assert len(reads) == 2 and ("terminated" in disk.data.keys()) == terminated
    assert disk.metadata["note"] == 1.5
    assert_same_dataset(mem, disk, exact_stats=False)


def test_minari_files_stream_into_a_disk_dataset(tmp_path):
    rng = np.random.default_rng(0)
    eps = []
    for n in (3, 5, 4):
        eps.append({"observations": rng.normal(size=(n + 1, 6)), "actions": rng.integers(0, 4, n),
                    "rewards": rng.normal(size=n), "terminations": np.r_[np.zeros(n - 1, bool), True],
                    "truncations": np.zeros(n, bool), "infos": {"action_mask": rng.random((n + 1, 4)) < 0.7}})
    write_minari_dataset("test/disk-v0", eps, root=tmp_path / "minari", observation_space=gym.spaces.Box(-9, 9, (6,)),
                         action_space=gym.spaces.Discrete(4))
    mem = TrajectoryDataset.from_minari("test/disk-v0", root=tmp_path / "minari")
    disk = TrajectoryDataset.from_memmap(minari_to_memmap("test/disk-v0", tmp_path / "disk", root=tmp_path / "minari", chunk=2))
    assert disk.discrete and disk.n_actions == 4
    assert_same_dataset(mem, disk, exact_stats=False)


def test_disk_datasets_refuse_to_overwrite_and_name_what_is_missing(tmp_path):
    mem = TrajectoryDataset.from_episodes(episodes(), source="toy")
    mem.to_memmap(tmp_path / "toy")
    with pytest.raises(FileExistsError, match=f"{tmp_path / 'toy'} exists; a memmap dataset is written to a new"):
        mem.to_memmap(tmp_path / "toy")
    with pytest.raises(FileExistsError, match="exists"):
        write_memmap(tmp_path / "toy", episodes(), source="toy")
    (tmp_path / "cut.tmp").mkdir()  # a write killed before its rename
    with pytest.raises(FileNotFoundError, match=r"cut is not a torchrl_lpt memmap dataset.*cut\.tmp next to it"):
        TrajectoryDataset.from_memmap(tmp_path / "cut")
    with pytest.raises(ValueError, match="no trajectories"):
        write_memmap(tmp_path / "empty", [], source="toy")
    assert not (tmp_path / "empty").exists()
