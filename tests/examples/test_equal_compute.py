"""experiments/equal_compute.py: baselines stop at a budget through the training callback; the summary reads
every method at LPT's budget and pairs LPT-EI with each baseline seed by seed."""
import json

import numpy as np
import pytest
import torch

from _examples import load_example
from _two_mode import two_mode_dataset
from torchrl_lpt.baselines.bc import train_bc
from torchrl_lpt.baselines.cql import cql_config, train_cql
from torchrl_lpt.baselines.dt import dt_config, train_dt
from torchrl_lpt.baselines.iql import iql_config, train_iql


@pytest.mark.parametrize("train", ["bc", "dt", "cql", "iql"])
def test_a_callback_sees_every_step_acts_with_the_weights_and_stops_training(train):
    data = two_mode_dataset(16)
    seen, modes, weights = [], [], []

    def net_of(result):
        return result.net if train == "bc" else result.actor

    def callback(done, result):
        seen.append(done)
        net = net_of(result)
        policy = result.policy(1.0) if train == "dt" else result.policy()  # acting sets eval mode
        modes.append(policy is not None and not net.training)
        weights.append(torch.cat([p.detach().flatten() for p in net.parameters()]).clone())
        return done == 7

    small = dict(hidden=16, batch_size=8)
    if train == "bc":
        res = train_bc(data, steps=50, progress=False, callback=callback)
    elif train == "dt":
        res = train_dt(data, dt_config(dict(hidden=16, n_layers=1, n_heads=1, batch_size=4, context_length=2)),
                       steps=50, progress=False, callback=callback)
    elif train == "cql":
        res = train_cql(data, cql_config(dict(small, num_random=2)), steps=50, progress=False, callback=callback)
    else:
        res = train_iql(data, iql_config(small), steps=50, progress=False, callback=callback)
    assert seen == list(range(1, 8))  # stopped after step 7 of 50
    assert all(modes)
    # the policy the callback gets acts with the weights of that step: they change from one step to the next
    assert all(not torch.equal(a, b) for a, b in zip(weights, weights[1:]))
    final = torch.cat([p.detach().flatten() for p in net_of(res).parameters()])
    assert torch.equal(final, weights[-1])
    assert not net_of(res).training and res.wall_time > 0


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


def test_a_second_job_with_other_settings_is_refused_before_any_work(tmp_path):
    ec = load_example("equal_compute", "experiments")
    args = ec.parse_args(["--steps", "400", "--out", str(tmp_path)])
    assert ec.check_same_study(tmp_path, args) == {}  # an empty OUT: nothing to compare with
    study = {k: getattr(args, k) for k in ec.STUDY_KEYS}
    (tmp_path / "run.json").write_text(json.dumps({"study": study, "commands": ["python ..."]}))
    # other seeds, baselines and --extend: the same study
    same = ec.parse_args(["--steps", "400", "--out", str(tmp_path), "--seeds", "3", "--baseline", "cql",
                          "--extend", "2"])
    assert ec.check_same_study(tmp_path, same)["commands"] == ["python ..."]
    with pytest.raises(SystemExit, match="--steps 400 there, 250 here"):
        ec.check_same_study(tmp_path, ec.parse_args(["--steps", "250", "--out", str(tmp_path)]))
    with pytest.raises(SystemExit, match="--overrides"):
        ec.check_same_study(tmp_path, ec.parse_args(["--steps", "400", "--out", str(tmp_path), "return_sigma=1"]))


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


@pytest.mark.slow
def test_a_later_job_adds_baselines_to_finished_seeds_at_their_budget(tmp_path, monkeypatch, capsys):
    """A finished seed asked for a baseline it lacks: LPT is not trained again, its rows stay as they were, and
    the new baseline (CQL on dense and delayed rewards here) is trained to the budget LPT's rows recorded."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    ec = load_example("equal_compute", "experiments")
    out = tmp_path / "run"
    common = ["--dataset", "maze2d-umaze", "--dataset-steps", "2000", "--steps", "3", "--points", "1",
              "--eval-episodes", "1", "--n-envs", "1", "--no-diagnose", "--out", str(out)]
    ec.main(common + ["--baseline", "bc"])
    first = json.loads((out / "seed0" / "curves.json").read_text())
    capsys.readouterr()
    ec.main(common + ["--baseline", "bc", "--baseline", "cql", "--rewards", "both"])
    log = capsys.readouterr().out
    assert "seed 0: done" in log and "without CQL, CQL (delayed)" in log and "LPT-EI point" not in log
    rows = json.loads((out / "seed0" / "curves.json").read_text())
    assert rows[:len(first)] == first  # LPT's and BC's rows untouched
    new = {r["method"]: r for r in rows[len(first):]}
    assert set(new) == {"CQL", "CQL (delayed)"}
    budget = ec.lpt_budget(first, 1)
    assert all(r["cpu_s"] >= budget and r["step"] > 3 for r in new.values())
    assert len(json.loads((out / "run.json").read_text())["commands"]) == 2
    ec.main(common + ["--baseline", "cql", "--rewards", "both"])  # everything asked is there: nothing trains
    assert "seed 0: done" in capsys.readouterr().out
    assert json.loads((out / "seed0" / "curves.json").read_text()) == rows


def test_the_untuned_script_asks_each_dataset_for_its_baselines_and_rewards(tmp_path):
    """experiments/untuned.sh with a stand-in `python` that logs its arguments: the mazes get DT-final, DT-RTG
    and BC on dense rewards, locomotion also CQL and IQL on both; BASELINES without a reward-based one runs
    dense (the example refuses --rewards otherwise), whatever dataset came before."""
    import os
    import subprocess
    from pathlib import Path

    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    log = tmp_path / "calls"
    (bin_dir / "python").write_text(f'#!/bin/sh\necho "$*" >> {log}\n')
    (bin_dir / "python").chmod(0o755)
    script = Path(__file__).resolve().parents[2] / "experiments" / "untuned.sh"

    def calls(env=None, *datasets):
        log.unlink(missing_ok=True)
        subprocess.run(["bash", str(script), str(tmp_path / "out"), "7", *datasets], check=True,
                       env={**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}", **(env or {})})
        return [line for line in log.read_text().splitlines() if "equal_compute.py" in line]

    maze, walker = calls(None, "maze2d-large", "walker2d-medium-replay")
    assert "--baseline dt --baseline dt-rtg --baseline bc --rewards dense" in maze
    assert "--eval-episodes 20" in maze and "--steps 7" in maze and "--extend 3" in maze
    assert "--baseline cql --baseline iql --rewards both" in walker and "--eval-episodes 10" in walker
    walker, = calls({"BASELINES": "dt", "SEEDS": "3 4", "EXTEND": "1.25"}, "walker2d-medium-replay")
    assert walker.endswith("--baseline dt --rewards dense") and "--seeds 3 4" in walker and "--extend 1.25" in walker
