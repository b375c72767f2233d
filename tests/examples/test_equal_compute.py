"""experiments/equal_compute.py: baselines stop at a budget through the training callback; the summary reads
every method at LPT's budget and pairs LPT-EI with each baseline seed by seed."""
import json

import numpy as np
import pytest
import torch

from _examples import load_example
from _two_mode import two_mode_dataset
from torchrl_lpt.baselines.bc import train_bc
from torchrl_lpt.baselines.dt import dt_config, train_dt


@pytest.mark.parametrize("train", ["bc", "dt"])
def test_a_callback_sees_every_step_acts_with_the_weights_and_stops_training(train):
    data = two_mode_dataset(16)
    seen, modes = [], []

    def callback(done, result):
        seen.append(done)
        net = result.actor if train == "dt" else result.net
        policy = result.policy(1.0) if train == "dt" else result.policy()  # acting sets eval mode
        modes.append(policy is not None and not net.training)
        return done == 7

    if train == "bc":
        res = train_bc(data, steps=50, progress=False, callback=callback)
    else:
        res = train_dt(data, dt_config(dict(hidden=16, n_layers=1, n_heads=1, batch_size=4, context_length=2)),
                       steps=50, progress=False, callback=callback)
    assert seen == list(range(1, 8))  # stopped after step 7 of 50
    assert all(modes)
    net = res.actor if train == "dt" else res.net
    assert not net.training and res.wall_time > 0


def _rows(method_scores: dict, points=2, budget=100.0):
    rows = []
    for method, scores in method_scores.items():
        for p, s in zip(range(1, points + 1), scores):
            rows.append({"method": method, "point": p, "step": 10 * p, "cpu_s": budget * p / points, "score": s,
                         "success": 0.5})
    return rows


def test_the_summary_reads_each_method_at_the_budget_and_pairs_by_seed(tmp_path):
    ec = load_example("equal_compute", "experiments")
    (tmp_path / "run.json").write_text(json.dumps({"dataset": "toy", "steps": 20, "points": 2, "eval_episodes": 3,
                                                   "target": 1.0, "command": "python experiments/equal_compute.py"}))
    lpt = {0: 30.0, 1: 34.0, 2: 38.0}
    dt = {0: 20.0, 1: 36.0, 2: 22.0}
    low = {0: 25.0, 1: 36.0, 2: 30.0}  # LPT planned for y = 0 on the same starts
    gain = {0: 0.02, 1: 0.04}  # seed 2 has no diagnostics
    for seed in lpt:
        rows = _rows({"LPT-EI": [0.0, lpt[seed]], "DT-final": [5.0, dt[seed], 99.0],  # a 3rd point: past the budget
                      "LPT": [None, lpt[seed] - 1], ec.STEER: [None, low[seed]]})
        (tmp_path / f"seed{seed}").mkdir()
        (tmp_path / f"seed{seed}" / "curves.json").write_text(json.dumps([r for r in rows if r["score"] is not None]))
        if seed in gain:
            (tmp_path / f"seed{seed}" / "diagnostics.json").write_text(json.dumps({"info_gain": gain[seed]}))
    text = ec.summarize(tmp_path)
    assert f"| LPT-EI | {np.mean(list(lpt.values())):.1f} [" in text
    assert ec.STEER not in text.split("Plan steers")[0]  # a diagnostic, not a method of the table
    assert "information gain +0.030 [" in text and "(2 seeds;" in text
    steers = np.mean([lpt[s] - 1 - low[s] for s in lpt])
    assert f"seed by seed): score {steers:+.1f} [" in text and "(2 of 3 seeds above 0 in score)" in text
    assert f"| DT-final | {np.mean(list(dt.values())):.1f} [" in text  # read at point 2, not 3
    diff = np.mean([lpt[s] - dt[s] for s in lpt])
    assert f"| LPT-EI − DT-final | {diff:+.1f} [" in text and "| 2 of 3 |" in text
    assert (tmp_path / "summary.md").read_text() == text
    assert (tmp_path / "curves.png").stat().st_size > 0


def test_bad_flags_are_refused_before_any_work(capsys):
    ec = load_example("equal_compute", "experiments")
    for argv, expected in ((["--points", "0"], "--points must be >= 1"), (["--extend", "0.5"], "--extend must be >= 1")):
        with pytest.raises(SystemExit):
            ec.parse_args(argv)
        assert expected in capsys.readouterr().err


def test_a_loaded_machine_is_named_before_the_budgets_are_measured(capsys, monkeypatch):
    ec = load_example("equal_compute", "experiments")
    monkeypatch.setattr("os.getloadavg", lambda: (7.3, 5.0, 3.0))
    assert ec.warn_if_loaded() == 7.3
    assert "load average 7.3 before this job started" in capsys.readouterr().err
    monkeypatch.setattr("os.getloadavg", lambda: (0.2, 0.5, 0.5))
    ec.warn_if_loaded()
    assert capsys.readouterr().err == ""


@pytest.mark.slow
def test_a_tiny_run_end_to_end(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    ec = load_example("equal_compute", "experiments")
    out = tmp_path / "run"
    ec.main(["--dataset", "maze2d-umaze", "--dataset-steps", "2000", "--steps", "3", "--points", "1",
             "--eval-episodes", "1", "--n-envs", "1", "--baseline", "bc", "--out", str(out)])
    rows = json.loads((out / "seed0" / "curves.json").read_text())
    by = {r["method"]: r for r in rows}
    assert set(by) == {"LPT-EI", "LPT", ec.STEER, "BC"}
    assert by["BC"]["cpu_s"] >= by["LPT-EI"]["cpu_s"] and by["BC"]["step"] > 3  # BC's steps are cheaper
    assert by[ec.STEER]["cpu_s"] == by["LPT"]["cpu_s"]  # measured outside the clock, at LPT's budget
    assert "info_gain" in json.loads((out / "seed0" / "diagnostics.json").read_text())
    assert (out / "seed0" / "checkpoint.pt").is_file()
    assert "Plan used: information gain" in (out / "summary.md").read_text()
    assert torch.get_num_threads() == 1


@pytest.mark.slow
def test_a_baseline_stopped_by_its_step_cap_still_has_its_budget_point(tmp_path, monkeypatch, capsys):
    """--max-steps below what fits in the budget: the baseline's last weights are evaluated as the budget point,
    at the CPU seconds they reached (the summary reads the budget point of every method and seed)."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    ec = load_example("equal_compute", "experiments")
    out = tmp_path / "run"
    ec.main(["--dataset", "maze2d-umaze", "--dataset-steps", "2000", "--steps", "3", "--points", "1",
             "--eval-episodes", "1", "--n-envs", "1", "--baseline", "bc", "--max-steps", "2", "--no-diagnose",
             "--out", str(out)])
    rows = json.loads((out / "seed0" / "curves.json").read_text())
    bc = [r for r in rows if r["method"] == "BC"]
    lpt = next(r for r in rows if r["method"] == "LPT-EI")
    assert [(r["point"], r["step"]) for r in bc] == [(1, 2)] and bc[0]["cpu_s"] < lpt["cpu_s"]
    assert "the step cap (2) came at" in capsys.readouterr().out
