"""The plan diagnostics in plain words: the sentence of the summary and the explained figures (--verbose, CLI)."""
import dataclasses

from torchrl_lpt.diagnostics import EXPLAINED, PLAN_USED_NATS, PlanDiagnostics, explain, plan_use_sentence


def figures(**values) -> PlanDiagnostics:
    return PlanDiagnostics(**({f.name: 0.0 for f in dataclasses.fields(PlanDiagnostics)} | {"n_traj": 8} | values))


def test_the_sentence_says_whether_the_plan_is_used_and_whether_planning_reaches_the_best():
    ignored = plan_use_sentence(figures(info_gain=PLAN_USED_NATS / 10))
    assert ignored.startswith("The plan is ignored") and "acts like behaviour cloning" in ignored
    used = plan_use_sentence(figures(info_gain=0.23, plan_gain_top=0.05, target_return=54.0, top_return_mean=54.0))
    assert used == ("The plan is used: a trajectory's own plan explains its actions better than a random plan "
                    "(+0.23 nats per step); planning for y = 54 moves the policy towards the set's best trajectories "
                    "(mean return 54; +0.05 nats per step).")
    assert "does not move" in plan_use_sentence(figures(info_gain=0.23, plan_gain_top=-0.08))


def test_the_sentence_turns_to_the_matched_plans_when_the_best_trajectories_return_less_than_y():
    # halfcheetah-medium-replay: the 7 held-out trajectories are early, poor ones (mean return -178) and y = 3687
    poor = figures(info_gain=0.8, plan_gain_top=-0.98, plan_gain_top_matched=0.11, target_return=3687.0,
                   top_return_mean=-178.5)
    assert plan_use_sentence(poor).endswith(
        "planning for y = 3687 does not move the policy towards the set's best trajectories (mean return -178.5; "
        "-0.98 nats per step). They return less than y: planned for their own returns, the plans explain them "
        "better than a random plan (+0.11 nats per step).")
    assert "explain them no better" in plan_use_sentence(dataclasses.replace(poor, plan_gain_top_matched=-0.2))
    assert "They return less" not in plan_use_sentence(dataclasses.replace(poor, plan_gain_top_matched=float("nan")))
    assert "They return less" not in plan_use_sentence(dataclasses.replace(poor, top_return_mean=3687.0))


def test_every_figure_is_explained_once():
    assert set(EXPLAINED) == {f.name for f in dataclasses.fields(PlanDiagnostics)} - {"n_traj"}
    text = explain(figures(info_gain=0.23, target_return=54.0))
    assert "  info_gain = +0.23: " in text and "  target_return = 54: " in text and "docs/model.md" in text
    assert all(text.count(f"  {name} = ") == 1 for name in EXPLAINED)
