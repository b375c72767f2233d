"""The rolling window that LPTActor and DTPolicy share: reset at is_init, pushed each step, primed on envs."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Unbounded

from torchrl_lpt.rolling import RollingWindow, discrete_action, push, window_timesteps

SPECS = {"plan": Unbounded(shape=(2,)), "obs": Unbounded(shape=(3, 1)), "step": Unbounded(shape=(1,), dtype=torch.int64)}


def window():
    return RollingWindow("Policy", SPECS, windows=("obs",), step="step")


def test_begin_zeroes_the_window_of_new_episodes_only_and_leaves_the_input_alone():
    obs_win = torch.arange(6.0).reshape(2, 3, 1)
    td = TensorDict({"observation": torch.ones(2, 1), "is_init": torch.tensor([[True], [False]]),
                     "plan": torch.ones(2, 2), "obs": obs_win.clone(), "step": torch.tensor([[3], [5]])}, [2])
    _, obs, is_init, state = window().begin(td, observation_key="observation", obs_dim=1)
    assert is_init.tolist() == [True, False]
    assert state["obs"][0].eq(0).all() and torch.equal(state["obs"][1], obs_win[1])
    assert state["step"].flatten().tolist() == [0, 5]
    assert torch.equal(state["plan"], torch.ones(2, 2))  # not a window: the policy's business
    assert torch.equal(td["obs"], obs_win) and td["step"].flatten().tolist() == [3, 5]


def test_a_tensordict_without_state_starts_from_zeros_and_errors_name_the_fix():
    td = TensorDict({"observation": torch.ones(4, 1), "is_init": torch.zeros(4, 1, dtype=torch.bool)}, [4])
    state = window().begin(td, observation_key="observation", obs_dim=1).state
    assert state["obs"].shape == (4, 3, 1) and not state["obs"].any() and state["step"].dtype == torch.int64
    with pytest.raises(KeyError, match="InitTracker"):
        window().begin(td.exclude("is_init"), observation_key="observation", obs_dim=1)
    with pytest.raises(ValueError, match="Policy: 'observation' has 1 features, the model was trained on 2"):
        window().begin(td, observation_key="observation", obs_dim=2)


def test_advance_pushes_the_newest_entry_and_end_restores_the_batch_shape():
    td = TensorDict({"observation": torch.ones(2, 3, 1), "is_init": torch.zeros(2, 3, 1, dtype=torch.bool)}, [2, 3])
    w = window()
    flat, obs, _, state = w.begin(td, observation_key="observation", obs_dim=1)
    assert flat.shape == (6,)
    nxt = w.advance(state, {"obs": torch.full((6, 1), 7.0)})
    assert nxt["obs"][:, -1].eq(7).all() and nxt["obs"][:, :-1].eq(0).all() and nxt["step"].eq(1).all()
    out = w.end(td, flat, nxt)
    assert out is td and td["next", "obs"].shape == (2, 3, 3, 1) and td["next", "step"].eq(1).all()
    assert torch.equal(push(torch.arange(3.0)[None, :, None], torch.tensor([[9.0]])).flatten(),
                       torch.tensor([1.0, 2.0, 9.0]))


def test_window_timesteps_mark_the_padding_before_the_episode_start():
    assert window_timesteps(torch.tensor([[1], [4]]), 3).tolist() == [[-1, 0, 1], [2, 3, 4]]


def test_the_primer_registers_the_state_and_zeroes_it_at_reset():
    from torchrl.envs import GymEnv, InitTracker, TransformedEnv

    env = TransformedEnv(GymEnv("Pendulum-v1"), InitTracker())
    env.append_transform(window().primer())
    td = env.reset()
    assert td["obs"].shape == (3, 1) and td["plan"].shape == (2,) and not td["obs"].any()


def test_discrete_action_never_picks_an_illegal_action():
    logits = torch.tensor([[5.0, 1.0, 0.0], [0.0, 0.0, 9.0]])
    mask = torch.tensor([[False, True, True], [True, True, False]])
    assert discrete_action(logits, mask, sample=False).argmax(-1).tolist() == [1, 0]
    torch.manual_seed(0)
    drawn = torch.stack([discrete_action(logits, mask, sample=True) for _ in range(50)])
    assert drawn.sum(-1).eq(1).all() and not (drawn.bool() & ~mask).any()
