"""TrajectoryDataset.split: disjoint parts that together are the dataset, in the same return units."""
import numpy as np
import pytest
import torch

from torchrl_lpt.data import TrajectoryDataset
from torchrl_lpt.data import Episode


def dataset(n=20):
    rng = np.random.default_rng(0)
    eps = [Episode(rng.normal(size=(t, 3)).astype(np.float32), rng.uniform(-1, 1, (t, 2)).astype(np.float32),
                   np.eye(1, t).ravel() * i) for i, t in enumerate(rng.integers(2, 9, n))]  # return i
    return TrajectoryDataset.from_episodes(eps)


def test_parts_are_disjoint_cover_the_data_and_keep_the_units():
    ds = dataset()
    train, held = ds.split(0.25, seed=3)
    assert (len(train), len(held)) == (15, 5)
    returns = sorted(train.returns.tolist() + held.returns.tolist())
    assert returns == sorted(ds.returns.tolist())  # every return i appears once: a partition
    assert train.return_loc == ds.return_loc and held.return_scale == ds.return_scale
    assert train.data["traj_index"].tolist() == list(range(15))
    torch.testing.assert_close(held.lengths, ds.lengths[torch.isin(ds.returns, held.returns)])
    again, _ = ds.split(0.25, seed=3)
    assert again.returns.tolist() == train.returns.tolist()  # deterministic per seed
    assert ds.split(0.25, seed=4)[1].returns.tolist() != held.returns.tolist()


@pytest.mark.parametrize("fraction", [0.0, 1.0, 0.01])
def test_bad_fractions_are_named(fraction):
    with pytest.raises(ValueError, match="heldout_fraction"):
        dataset().split(fraction)
