"""The Connect Four generator: Minari round trip, replayable episodes, behaviour labels, trajectory buffer."""
from __future__ import annotations

import numpy as np
import pytest

from torchrl_lpt.data import load_minari_dataset, minari_io
from torchrl_lpt.envs.connect_four import encode_observation, legal_columns
from torchrl_lpt.envs.connect_four.solver import play_moves
from torchrl_lpt.generators import GENERATORS, connect_four, get_generator

STEPS = 240
# exact solves from ply 16 on keep a cold cache cheap; the data format is what is tested here
FAST = {"workers": 1, "exact_from_ply": 16, "progress": False}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("minari")
    cache = tmp_path_factory.mktemp("c4cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TORCHRL_LPT_C4_CACHE", str(cache))
        path = connect_four.generate("connect-four", steps=STEPS, root=root, seed=0, **FAST)
    return root, path


def test_registered_for_the_cli():
    assert GENERATORS["connect-four"] == "torchrl_lpt.generators.connect_four"
    module = get_generator("connect-four")
    assert module is connect_four and module.DEFAULT_STEPS["connect-four"] > STEPS


def test_minari_round_trip(dataset):
    root, path = dataset
    ds_id = connect_four.dataset_id()
    assert path == minari_io.dataset_path(ds_id, root)
    data = load_minari_dataset(ds_id, root)
    episodes = list(data.iterate_episodes())
    assert sum(len(ep.rewards) for ep in episodes) >= STEPS and data.total_steps == sum(len(e.rewards) for e in episodes)
    for ep in episodes:
        T = len(ep.actions)
        assert ep.observations.shape == (T + 1, 84) and ep.infos["action_mask"].shape == (T + 1, 7)
        assert (ep.rewards[:-1] == 0).all() and ep.rewards[-1] in (-1.0, 0.0, 1.0)
        assert ep.terminations[-1] and not ep.terminations[:-1].any() and not ep.truncations.any()
        # every recorded action is legal where it was taken; the final board offers no move
        assert ep.infos["action_mask"][np.arange(T), ep.actions].all() and not ep.infos["action_mask"][-1].any()
        assert len(set(ep.infos["behaviour"].tolist())) == 1
    labels = connect_four.behaviour_labels(ds_id, root)
    assert set(labels.tolist()) == {0, 1}  # both behaviour policies appear
    meta = minari_io.read_metadata(ds_id, root)["torchrl_lpt"]
    assert meta["behaviours"] == ["specialised", "optimal"] and meta["epsilon"] == 0.01
    for label, name in enumerate(meta["behaviours"]):
        returns = np.array([ep.rewards.sum() for ep, lab in zip(episodes, labels) if lab == label])
        assert meta["outcomes"][name]["games"] == len(returns)
        assert meta["outcomes"][name]["return_mean"] == pytest.approx(returns.mean())
    # the specialised player stakes its first moves on column 6
    spec = [ep for ep, lab in zip(episodes, labels) if lab == 0]
    assert all(ep.actions[0] == 6 for ep in spec)


def test_episodes_replay_to_the_stored_observations(dataset):
    root, _ = dataset
    data = load_minari_dataset(connect_four.dataset_id(), root)
    for ep in list(data.iterate_episodes())[:40]:
        cur = mask = 0  # (stones of the player to move, all stones), replayed move by move
        for t, (a, reply) in enumerate(zip(ep.actions, ep.infos["opponent_column"][1:])):
            agent_stones = cur  # the agent is to move at every recorded step
            obs = encode_observation(np.array([agent_stones], np.uint64), np.array([mask], np.uint64))[0]
            assert np.array_equal(obs, ep.observations[t])
            assert legal_columns(np.array([mask], np.uint64))[0].tolist() == ep.infos["action_mask"][t].tolist()
            cur, mask, _ = play_moves([int(a)] + ([int(reply)] if reply >= 0 else []), cur, mask)
        last = t == len(ep.actions) - 1 and reply < 0
        agent_stones = cur ^ mask if last else cur  # the game may have ended on the agent's move
        obs = encode_observation(np.array([agent_stones], np.uint64), np.array([mask], np.uint64))[0]
        assert np.array_equal(obs, ep.observations[-1])


def test_trajectory_buffer_round_trip(dataset):
    from torchrl_lpt.data import TrajectoryDataset

    root, _ = dataset
    ds_id = connect_four.dataset_id()
    data = TrajectoryDataset.from_minari(ds_id, root)
    episodes = list(load_minari_dataset(ds_id, root).iterate_episodes())
    assert len(data) == len(episodes) and data.discrete
    assert data.returns.tolist() == [float(ep.rewards[-1]) for ep in episodes]
    assert data.lengths.tolist() == [len(ep.actions) for ep in episodes]
    td = data.data
    for i in (0, len(episodes) - 1):
        T = len(episodes[i].actions)
        assert td["action"][i, :T].argmax(-1).tolist() == episodes[i].actions.tolist()
        assert td["action_mask"][i, :T].tolist() == episodes[i].infos["action_mask"][:T].tolist()
        assert td["mask"][i].sum() == T


def test_reuse_and_bad_input(dataset, capsys):
    root, path = dataset
    assert connect_four.generate("connect-four", steps=STEPS, root=root, seed=0, **FAST) == path
    assert "reusing" in capsys.readouterr().out
    with pytest.raises(ValueError, match="steps must be >= 1"):
        connect_four.generate("connect-four", steps=0, root=root, force=True, **FAST)
    with pytest.raises(KeyError, match="unknown Connect Four dataset"):
        connect_four.generate("connect-five", root=root)


def test_opening_check_decodes_the_visited_positions(dataset):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # benchmarks/ lives at the repo root
    from benchmarks.c4_opening_check import visited_positions
    from torchrl_lpt.data import TrajectoryDataset

    root, _ = dataset
    ds = TrajectoryDataset.from_minari(connect_four.dataset_id(), root=root)
    positions = visited_positions(ds, max_ply=6)
    assert dict(positions[0]) == {(0, 0): len(ds)}  # every game starts on the empty board
    assert sum(positions[1].values()) == len(ds)  # no game ends with the first stone
    assert set(positions) == set(range(6))
    for ply, counter in positions.items():
        assert sum(counter.values()) <= len(ds)
        for cur, mask in counter:
            # the player to move has ply // 2 stones, all of them on the board
            assert mask.bit_count() == ply and cur & ~mask == 0 and cur.bit_count() == ply // 2
    # the specialised player's opening (column 6) and the optimal player's both appear at ply 1
    first = {play_moves([c])[:2] for c in (3, 6)}
    assert first <= set(positions[1])
