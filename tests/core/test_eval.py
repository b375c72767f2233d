"""evaluate(): first-episode returns, normalised scores, success, ParallelEnv and Collector with the LPT actor."""
import functools

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_lpt.data.references import normalized_score
from torchrl_lpt.envs.pointmaze import make_pointmaze_torchrl_env
from torchrl_lpt.eval import EvalResult, aggregate_seeds, episode_success, evaluate, mean_std

pytest.importorskip("gymnasium_robotics")

LATENT = (2, 8)
# PointMaze umaze with a 10-step horizon: every first episode ends (truncated) at step 10.
SHORT_UMAZE = functools.partial(make_pointmaze_torchrl_env, "maze2d-umaze", max_episode_steps=10)


def tiny_actor(**kw):
    from torchrl_lpt.actor import LPTActor
    from torchrl_lpt.modules import make_prior, make_return_head, make_trajectory_generator

    gen = make_trajectory_generator(8, 2, latent_shape=LATENT, context_length=3, hidden=16, n_layers=1, n_heads=2,
                                    max_timestep=32, action_low=-1.0, action_high=1.0)
    return LPTActor(make_prior(LATENT, "mlp"), gen, make_return_head(LATENT), target_return=1.0,
                    langevin_steps=2, **kw).eval()


def test_first_episode_returns_lengths_and_normalized_scores():
    res = evaluate(tiny_actor(), SHORT_UMAZE, episodes=3, n_envs=2, max_steps=25, seed=1, parallel=False,
                   ref_scores=(0.0, 10.0))
    assert res.returns.shape == (3,) and res.lengths.tolist() == [10, 10, 10]  # first episode only, 2 rounds cut to 3
    np.testing.assert_allclose(res.normalized, normalized_score(res.returns, 0.0, 10.0))
    assert res.success.dtype == bool and res.success.shape == (3,)
    assert res.score_label == "normalized score"
    assert set(res.summary()) >= {"eval/return_mean", "eval/normalized_score", "eval/success_rate"}


def test_same_seed_same_rollouts_and_raw_label_without_refs():
    actor = tiny_actor()
    kw = dict(episodes=2, n_envs=2, max_steps=10, seed=3, parallel=False, keep_rollouts=True)
    a, b = evaluate(actor, SHORT_UMAZE, **kw), evaluate(actor, SHORT_UMAZE, **kw)
    assert a.normalized is None and "raw return" in a.score_label
    assert torch.equal(a.rollouts[0]["observation"], b.rollouts[0]["observation"])
    assert torch.equal(a.rollouts[0]["action"], b.rollouts[0]["action"])


def test_success_from_info_or_positive_reward():
    valid = torch.tensor([[True, True, False], [True, True, True]])
    roll = TensorDict({"next": TensorDict({"reward": torch.tensor([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])[..., None]},
                                          [2, 3])}, [2, 3])
    assert episode_success(roll, valid, "reward").tolist() == [False, True]  # the reward after the first done does not count
    assert episode_success(roll, valid, "auto") is None  # no success key: the env defines no success, reward > 0 is not one
    with pytest.raises(KeyError, match="success_from='info'"):
        episode_success(roll, valid, "info")
    roll["next", "success"] = torch.tensor([[True, False, False], [False, False, False]])[..., None]
    assert episode_success(roll, valid, "auto").tolist() == [True, False]
    assert episode_success(roll, valid, None) is None


def test_success_only_where_the_env_defines_it():
    from torchrl.envs import GymEnv

    # CartPole pays +1 every step and has no notion of success: no "100 % success"
    res = evaluate(None, functools.partial(GymEnv, "CartPole-v1"), episodes=2, n_envs=2, max_steps=5, parallel=False)
    assert res.returns.min() > 0 and res.success is None and "eval/success_rate" not in res.summary()
    # PointMaze reports info["success"]; it reaches the rollout as ("next", "success")
    res = evaluate(tiny_actor(), SHORT_UMAZE, episodes=2, n_envs=2, max_steps=10, parallel=False, keep_rollouts=True)
    assert ("next", "success") in res.rollouts[0].keys(True) and res.success.dtype == bool
    with pytest.raises(ValueError, match="success_from must be"):
        evaluate(None, SHORT_UMAZE, success_from="yes")


def test_mean_std_over_seeds():
    assert mean_std([1.0, 3.0]) == (2.0, 1.0)
    results = [EvalResult(returns=np.array([r, r]), lengths=np.array([5, 5]), success=np.array([True, False]),
                          normalized=np.array([10.0 * r, 10.0 * r])) for r in (1.0, 2.0, 3.0)]
    agg = aggregate_seeds(results)
    assert agg["n_seeds"] == 3 and agg["score_mean"] == pytest.approx(20.0)
    assert agg["success_mean"] == pytest.approx(0.5)
    with pytest.raises(ValueError, match="at least one"):
        mean_std([])


def test_bad_input():
    with pytest.raises(ValueError, match="episodes"):
        evaluate(tiny_actor(), SHORT_UMAZE, episodes=0)
    with pytest.raises(ValueError, match="ref_max > ref_min"):
        evaluate(tiny_actor(), SHORT_UMAZE, episodes=1, ref_scores=(5.0, 1.0))


def test_lpt_actor_in_parallel_env_workers():
    # workers are fresh processes: make_pointmaze_env registers gymnasium_robotics there itself
    res = evaluate(tiny_actor(), SHORT_UMAZE, episodes=2, n_envs=2, max_steps=12, parallel=True)
    assert res.lengths.tolist() == [10, 10]


def test_lpt_actor_with_collector():
    from torchrl.collectors import Collector
    from torchrl.envs import InitTracker, SerialEnv, TransformedEnv

    actor = tiny_actor()
    env = TransformedEnv(SerialEnv(2, SHORT_UMAZE), InitTracker())
    env.append_transform(actor.make_tensordict_primer())
    collector = Collector(env, actor, frames_per_batch=24, total_frames=24)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch["action"].shape[-1] == 2
    # plans are per episode: the plan is constant within an env's episode and re-drawn at the reset after step 10
    z = batch["next", "lpt_z"].reshape(2, -1, *LATENT)
    assert torch.equal(z[:, 0], z[:, 9])
    assert not torch.equal(z[:, 0], z[:, 10])


@pytest.mark.parametrize("parallel", [False, True])
def test_evaluate_leaves_the_thread_count_as_it_found_it(parallel, monkeypatch):
    # TorchRL 0.15's batched-env close() sets the thread count to
    # min(torchrl._THREAD_POOL_INIT, threads + workers), _THREAD_POOL_INIT being the count when
    # torchrl was imported (2 on two cores in a script that imports torchrl and then sets 1 thread).
    # evaluate() must hand the process back with the count it was given.
    import torchrl

    monkeypatch.setattr(torchrl, "_THREAD_POOL_INIT", 4)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        evaluate(tiny_actor(), SHORT_UMAZE, episodes=2, n_envs=2, max_steps=3, parallel=parallel)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_keep_num_threads_restores_after_an_error():
    from torchrl_lpt.eval import keep_num_threads

    before = torch.get_num_threads()
    with pytest.raises(RuntimeError):
        with keep_num_threads():
            torch.set_num_threads(before + 1)
            raise RuntimeError("boom")
    assert torch.get_num_threads() == before


def test_bootstrap_interval_brackets_the_mean_with_the_normal_theory_width():
    from torchrl_lpt.eval import bootstrap_ci

    rng = np.random.default_rng(0)
    few, many = rng.normal(10, 2, 5), rng.normal(10, 2, 200)
    lo, hi = bootstrap_ci(few)
    assert lo < few.mean() < hi
    lo2, hi2 = bootstrap_ci(many)
    assert lo2 < 10 < hi2
    # the normal-theory interval of the mean of 200 draws: 2 * 1.96 * 2 / sqrt(200) = 0.55 wide
    assert abs((hi2 - lo2) - 0.55) < 0.15
    assert all(np.isnan(bootstrap_ci([3.0])))
    with pytest.raises(ValueError, match="at least one"):
        bootstrap_ci([])


def test_a_progress_bar_counts_the_env_steps_and_changes_nothing(capsys):
    kw = dict(episodes=3, n_envs=2, max_steps=7, seed=4, parallel=False)
    actor = tiny_actor()
    quiet, shown = evaluate(actor, SHORT_UMAZE, **kw), evaluate(actor, SHORT_UMAZE, progress=True, **kw)
    assert np.array_equal(quiet.returns, shown.returns) and np.array_equal(quiet.lengths, shown.lengths)
    err = capsys.readouterr().err
    assert "evaluation (3 episodes)" in err and "/14 [" in err  # 2 rounds of 7 steps
