"""The plan diagnostics in plain words: the sentence of the summary and the explained figures (--verbose, CLI)."""
import dataclasses

from torchrl_lpt.diagnostics import EXPLAINED, PLAN_USED_NATS, PlanDiagnostics, explain, plan_use_sentence


def figures(**values) -> PlanDiagnostics:
    return PlanDiagnostics(**({f.name: 0.0 for f in dataclasses.fields(PlanDiagnostics)} | {"n_traj": 8} | values))


def test_the_sentence_says_whether_the_plan_is_used_and_whether_planning_reaches_the_best():
    ignored = plan_use_sentence(figures(info_gain=PLAN_USED_NATS / 10))
    assert ignored.startswith("The plan is ignored") and "acts like behaviour cloning" in ignored
    used = plan_use_sentence(figures(info_gain=0.23, plan_gain_top=0.05, target_return=54.0))
    assert used == ("The plan is used: a trajectory's own plan explains its actions better than a random plan "
                    "(+0.23 nats per step); planning for y = 54 moves the policy towards the best trajectories "
                    "(+0.05 nats per step).")
    assert "does not move" in plan_use_sentence(figures(info_gain=0.23, plan_gain_top=-0.08))


def test_every_figure_is_explained_once():
    assert set(EXPLAINED) == {f.name for f in dataclasses.fields(PlanDiagnostics)} - {"n_traj"}
    text = explain(figures(info_gain=0.23, target_return=54.0))
    assert "  info_gain = +0.23: " in text and "  target_return = 54: " in text and "docs/model.md" in text
    assert all(text.count(f"  {name} = ") == 1 for name in EXPLAINED)
