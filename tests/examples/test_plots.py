"""Figures: what each panel shows."""
import pytest
from torchrl_lpt import plots


def test_learning_curve_labels_its_axes_and_gives_the_return_loss_its_own(monkeypatch, tmp_path):
    figures = []
    monkeypatch.setattr(plots, "_save", lambda fig, path, **kw: figures.append(fig))
    train_only = [{"step": s, "train/loss_action": 1 / s, "train/loss_return": 0.5, "train/return_error": 0.1}
                  for s in range(10, 260, 10)]
    plots.learning_curve(train_only, tmp_path / "a.png")  # --eval-every 0: no evaluation panel
    plots.learning_curve(train_only + [{"step": 100, "eval/normalized_score": 12.0}], tmp_path / "b.png")
    action, ret, error = figures[0].axes  # the return error on the return panel's twin axis
    assert action.get_ylabel().startswith("action loss") and ret.get_ylabel().startswith("return loss")
    assert error.get_ylabel().startswith("|r(z) - y|") and action.get_xlabel() == ret.get_xlabel() == "gradient step"
    assert len(action.lines[0].get_xdata()) == 25 and action.lines[0].get_ydata()[0] == pytest.approx(0.1)
    assert ret.lines[0].get_ydata().tolist() == [0.5] * 25
    evaluation = [a for a in figures[1].axes if a.get_title() == "evaluation"]
    assert len(figures[1].axes) == 4 and evaluation[0].lines[0].get_ydata().tolist() == [12.0]
    assert evaluation[0].get_ylabel() == "normalized score"


def test_maze_figure_has_a_legend_and_draws_any_pointmaze_layout(monkeypatch, tmp_path):
    """A Minari PointMaze dataset with its own maze_map (here on PointMaze_UMaze-v3) gets the figure too."""
    pytest.importorskip("gymnasium_robotics")
    import gymnasium as gym
    import numpy as np

    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    layout = [[1, 1, 1, 1, 1], [1, 0, 0, "g", 1], [1, 0, 1, 1, 1], [1, 0, 0, 0, 1], [1, 1, 1, 1, 1]]
    maze = gym.make("PointMaze_UMaze-v3", maze_map=layout).unwrapped.maze
    figures = []
    monkeypatch.setattr(plots, "_save", lambda fig, path, **kw: figures.append(fig))
    path = [np.array([[0.0, 0.0], [1.0, 1.0]])]
    plots.maze_trajectories(maze, path, path, tmp_path / "m.png")
    plots.maze_trajectories("maze2d-umaze", path, path, tmp_path / "u.png")
    for fig in figures:
        labels = [t.get_text() for legend in fig.legends for t in legend.get_texts()]
        assert labels == ["a trajectory (one colour each)", "its start", "wall", "goal"]
    walls = [p for p in figures[0].axes[0].patches]
    assert len(walls) == sum(cell == 1 for row in layout for cell in row)  # the custom map's walls
    goal = [ln for ln in figures[0].axes[0].lines if ln.get_marker() == "*"]
    assert np.allclose(goal[0].get_xydata()[0], maze.cell_rowcol_to_xy(np.array([1, 3])))


def test_score_intervals_draws_each_method_its_mean_seeds_and_interval(monkeypatch, tmp_path):
    figures = []
    monkeypatch.setattr(plots, "_save", lambda fig, path: figures.append(fig))
    plots.score_intervals(["LPT", "BC"], [[1.0, 3.0, 5.0], [7.0]], [(1.5, 4.5), (float("nan"), float("nan"))],
                          tmp_path / "s.png")
    ax = figures[0].axes[0]
    assert [t.get_text() for t in ax.get_yticklabels()] == ["LPT", "BC"]
    bars = sorted((p.get_y() + p.get_height() / 2, p.get_width()) for p in ax.patches)
    assert [w for _, w in bars] == [7.0, 3.0]  # BC (bottom row): its one seed; LPT: the mean of three
    dots = [line.get_xdata().tolist() for line in ax.lines if line.get_marker() == "o"]
    assert sorted(map(len, dots)) == [1, 3]
    whiskers = [line.get_xdata().tolist() for line in ax.lines if line.get_marker() in ("None", "", None)
                and line.get_linestyle() == "-" and len(line.get_xdata()) == 2 and line.get_xdata()[0] != 0]
    assert whiskers == [[1.5, 4.5]]  # one interval: one seed has none


def test_aggregate_merges_runs_by_seed(tmp_path):
    import json
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "experiments"))
    import aggregate

    def run(name, seeds):
        d = tmp_path / name
        d.mkdir()
        per_seed = {str(s): {"LPT": {"score": float(s), "success": None}, "BC": {"score": -float(s), "success": None},
                             "train_time_s": 10.0 + s} for s in seeds}
        d.joinpath("results.json").write_text(json.dumps(
            {"dataset": "x", "score_label": "normalized score", "target_return": 1.0, "episodes": 2,
             "train_steps": 3, "per_seed": per_seed}))
        return d

    a, b = run("a", [0, 1]), run("b", [2, 3, 4])
    per_seed, meta = aggregate.load([a, b])
    text = aggregate.table(per_seed, meta)
    assert "| LPT | 2.0 ± 1.4 |" in text and "| BC | -2.0 ± 1.4 |" in text and "0.0, 1.0, 2.0, 3.0, 4.0" in text
    assert "wall time per seed: 10-14 s" in text
    aggregate.plot(per_seed, meta, tmp_path / "p.png")
    assert (tmp_path / "p.png").stat().st_size > 1000
    # the figure's title names a run of seeds by its ends (ten seeds in a list overflow the title)
    assert aggregate.seed_label(sorted(per_seed, key=int)) == "seeds 0-4"
    assert aggregate.seed_label(["0", "2", "5"]) == "seeds 0, 2, 5" and aggregate.seed_label(["3", "4"]) == "seeds 3, 4"
    with pytest.raises(ValueError, match="seed 2 of LPT appears in two runs"):
        aggregate.load([a, b, run("c", [2])])
    # one seed's methods from two runs: a new LPT next to the baselines of an earlier run
    new = run("new", [0, 1, 2, 3, 4])
    per_seed, _ = aggregate.load([f"{new}:LPT", f"{a}:BC", f"{b}:BC"])
    assert [per_seed[str(s)]["LPT"]["score"] for s in range(5)] == [0, 1, 2, 3, 4]
    assert aggregate.methods_of(per_seed) == ["LPT", "BC"] and per_seed["3"]["train_time_s"] == 13.0
    per_seed, meta = aggregate.load([f"{new}:LPT", f"{a}:BC"])  # BC has seeds 0, 1 only
    assert aggregate.methods_of(per_seed) == ["LPT"]
    assert "left out, not in every seed: BC" in aggregate.table(per_seed, meta)
    per_seed, _ = aggregate.load([a, b])  # LPT = s, BC = -s: LPT - BC = 2 s per seed
    text = aggregate.paired(per_seed, "LPT")
    assert "| BC | +4.00 |" in text and "+0.0, +2.0, +4.0, +6.0, +8.0" in text
    with pytest.raises(ValueError, match="not a method of every seed"):
        aggregate.paired(per_seed, "DT")
    with pytest.raises(ValueError, match="has no method \\['DT'\\]"):
        aggregate.load([f"{a}:DT"])
    # a glob in the run part, as the docs write it (the shell passes "DIR/s*:M" through unexpanded)
    seeds = tmp_path / "seeds"
    for s in (0, 1):
        (seeds / f"s{s}").mkdir(parents=True)
        (seeds / f"s{s}" / "results.json").write_text(json.dumps(
            {"dataset": "x", "score_label": "normalized score", "target_return": 1.0, "episodes": 2, "train_steps": 3,
             "per_seed": {str(s): {"LPT": {"score": 10.0 + s, "success": None}, "BC": {"score": 0.0, "success": None}}}}))
    (seeds / "notes").mkdir()  # no results.json: not a run
    per_seed, _ = aggregate.load([f"{seeds}/*:LPT"])
    assert {k: v["LPT"]["score"] for k, v in per_seed.items()} == {"0": 10.0, "1": 11.0}
    with pytest.raises(ValueError, match="no run .* matches"):
        aggregate.load([f"{tmp_path}/nothing*:LPT"])


def test_aggregate_gives_each_diagnostic_its_interval_over_seeds(tmp_path):
    import json
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "experiments"))
    import aggregate
    import numpy as np
    from torchrl_lpt.eval import bootstrap_ci

    gains = [0.01, 0.05, 0.03, 0.02, 0.04]
    per_seed = {str(s): {"LPT": {"score": 1.0, "success": None},
                         # a figure an older run of seed 0 predates is averaged over the other seeds
                         "diagnostics": {"LPT": {"plan_gain_top": g} | ({} if s == 0 else {"posterior_gain_top_other": g})}}
                for s, g in enumerate(gains)}
    (tmp_path / "results.json").write_text(json.dumps(
        {"dataset": "x", "score_label": "normalized score", "target_return": 1.0, "episodes": 2, "train_steps": 3,
         "per_seed": per_seed}))
    text = aggregate.table(*aggregate.load([tmp_path]))
    lo, hi = bootstrap_ci(np.array(gains))
    assert f"| `plan_gain_top` | +0.03 | [{lo:+.3g}, {hi:+.3g}] | 0.01, 0.05, 0.03, 0.02, 0.04 |" in text
    assert "| `posterior_gain_top_other` | +0.035 |" in text and "nan, 0.05, 0.03" in text
    assert "`info_gain`" not in text  # no seed has it


def test_tsne_says_what_to_look_for(monkeypatch, tmp_path):
    pytest.importorskip("sklearn")
    import torch

    figures = []
    monkeypatch.setattr(plots, "_save", lambda fig, path, **kw: figures.append(fig))
    z0, plan = torch.randn(20, 2, 3), torch.randn(4, 2, 3)
    plots.latent_tsne(z0, plan, z0, plan, tmp_path / "t.png", train_returns=torch.arange(20.0).numpy())
    title = figures[0]._suptitle.get_text()
    assert "Look for the x's among the high-return dots" in title and "never saw" in title
