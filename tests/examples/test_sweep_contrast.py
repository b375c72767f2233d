"""experiments/sweep_contrast.py: the y-contrast of target sweeps, against differences worked out by hand."""
import json

import numpy as np
import pytest
from _examples import load_example

from torchrl_lpt import plots
from torchrl_lpt.eval import bootstrap_ci

sweep_contrast = load_example("sweep_contrast", "experiments")


def write_sweep(path, rows, policy=None):
    """A target_sweep.py JSON; ``policy="dt"``: a DT sweep's (no weight, nothing planned)."""
    dt = policy == "dt"
    path.write_text(json.dumps({**({"policy": policy} if policy else {}), "rows": [
        {"target": t, "y": y, "w": None if dt else w, "plan_return_pred": None if dt else y / 2, "score": score,
         "returns": [score] * len(succ), "success": float(np.mean(succ)), "successes": succ}
        for t, y, w, score, succ in rows]}))
    return path


def test_contrast_pairs_the_two_rows_of_each_seed(tmp_path, capsys, monkeypatch):
    a = write_sweep(tmp_path / "a.json", [("0", 0.0, 1.0, 2.0, [True, False, False, False]),
                                          ("data_max", 52.0, 1.0, 5.0, [True, True, False, False]),
                                          ("data_max", 52.0, 3.0, 9.0, [True, True, True, False])])
    b = write_sweep(tmp_path / "b.json", [("0", 0.0, 1.0, 4.0, [False, True, True, False]),
                                          ("data_max", 52.0, 1.0, 3.0, [True, False, True, False])])
    res = sweep_contrast.main([str(a), str(b), "--out", str(tmp_path / "c.md")])
    assert [r["d_score"] for r in res["per_seed"]] == [3.0, -1.0]
    assert [r["d_success"] for r in res["per_seed"]] == [0.25, 0.0]
    # a: episode 1 succeeds only under the high plan; b: episode 0 only high, episode 1 only low
    assert [(r["only_high"], r["only_low"]) for r in res["per_seed"]] == [(1, 0), (1, 1)]
    assert res["d_score"]["mean"] == 1.0 and res["d_score"]["positive_seeds"] == 1
    assert res["d_score"]["ci95"] == pytest.approx(bootstrap_ci([3.0, -1.0]))
    assert "score difference: +1.00" in (tmp_path / "c.md").read_text()
    figures = []
    monkeypatch.setattr(plots, "_save", lambda fig, path: figures.append(fig))
    sweep_contrast.main([str(a), str(b), "--plot", str(tmp_path / "c.png")])
    score_ax, success_ax = figures[0].axes
    assert [ax.get_title() for ax in figures[0].axes] == ["normalised score", "success rate"]
    seeds = [line.get_ydata().tolist() for line in success_ax.lines if line.get_marker() == "o"]
    assert seeds == [[0.25, 0.5], [0.5, 0.5]]  # each seed: low row, then high row
    means = [line.get_ydata().tolist() for line in score_ax.lines if line.get_marker() == "s"]
    assert means == [[3.0, 4.0]]
    res = sweep_contrast.main([str(a), "--high", "data_max:3"])
    assert res["per_seed"][0]["d_score"] == 7.0 and res["per_seed"][0]["d_success"] == 0.5
    capsys.readouterr()


@pytest.mark.parametrize("argv, expected", [
    (["--high", "q0.9"], "has no row q0.9:1 (it has 0:1, data_max:1)"),
    (["--high", "data_max:x"], "the weight of 'data_max:x' is not a number"),
    (["--low", ":1"], "a row is TARGET[:W]"),
])
def test_bad_rows_are_named(tmp_path, capsys, argv, expected):
    a = write_sweep(tmp_path / "a.json", [("0", 0.0, 1.0, 2.0, [True]), ("data_max", 52.0, 1.0, 5.0, [True])])
    with pytest.raises(SystemExit):
        sweep_contrast.main([str(a), *argv])
    assert expected in capsys.readouterr().err


def test_missing_file_is_refused(tmp_path, capsys):
    with pytest.raises(SystemExit):
        sweep_contrast.main([str(tmp_path / "none.json")])
    assert "no such sweep file" in capsys.readouterr().err


def test_dt_sweeps_are_contrasted_by_target_alone_and_not_mixed_with_lpt(tmp_path, capsys, monkeypatch):
    a = write_sweep(tmp_path / "a.json", [("0", 0.0, None, 10.0, [False, True, False, False]),
                                          ("data_max", 52.0, None, 19.0, [True, True, True, False])], policy="dt")
    b = write_sweep(tmp_path / "b.json", [("0", 0.0, None, 6.0, [True, False]),
                                          ("data_max", 52.0, None, 5.0, [False, True])], policy="dt")
    res = sweep_contrast.main([str(a), str(b), "--out", str(tmp_path / "c.md")])
    assert res["policy"] == "dt"
    assert [r["d_score"] for r in res["per_seed"]] == [9.0, -1.0]
    assert [r["d_success"] for r in res["per_seed"]] == [0.5, 0.0]
    assert [(r["only_high"], r["only_low"]) for r in res["per_seed"]] == [(2, 0), (1, 1)]
    text = (tmp_path / "c.md").read_text()
    assert text.startswith("DT baseline, token `data_max` minus `0`") and "| a.json | 52 / 0 | - |" in text
    figures = []
    monkeypatch.setattr(plots, "_save", lambda fig, path: figures.append(fig))
    sweep_contrast.main([str(a), str(b), "--plot", str(tmp_path / "c.png")])
    assert figures[0].axes[0].get_xticklabels()[0].get_text() == "y=0"  # no weight in a DT label
    lpt = write_sweep(tmp_path / "lpt.json", [("0", 0.0, 1.0, 2.0, [True]), ("data_max", 52.0, 1.0, 5.0, [True])])
    with pytest.raises(SystemExit):
        sweep_contrast.main([str(a), str(lpt)])
    assert "the sweeps mix policies ['dt', 'lpt']" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        sweep_contrast.main([str(a), "--high", "q0.9"])
    assert "has no row q0.9:1 (it has 0, data_max)" in capsys.readouterr().err


def test_minus_pairs_each_seeds_effect_with_the_other_groups(tmp_path, capsys):
    lpt = [write_sweep(tmp_path / f"lpt{i}.json", rows) for i, rows in enumerate([
        [("0", 0.0, 1.0, 2.0, [True, False]), ("data_max", 52.0, 1.0, 5.0, [True, True])],      # +3, +50 %
        [("0", 0.0, 1.0, 4.0, [False, False]), ("data_max", 52.0, 1.0, 4.5, [True, False])]])]  # +0.5, +50 %
    dt = [write_sweep(tmp_path / f"dt{i}.json", rows, policy="dt") for i, rows in enumerate([
        [("0", 0.0, None, 1.0, [False, False]), ("data_max", 52.0, None, 9.0, [True, True])],   # +8, +100 %
        [("0", 0.0, None, 6.0, [True, False]), ("data_max", 52.0, None, 5.0, [True, False])]])]  # -1, 0
    res = sweep_contrast.main([*map(str, lpt), "--minus", *map(str, dt), "--out", str(tmp_path / "c.md")])
    diff = res["difference"]
    assert diff["d_score"]["per_seed"] == [-5.0, 1.5] and diff["d_score"]["mean"] == -1.75
    assert diff["d_success"]["per_seed"] == [-0.5, 0.5] and diff["d_success"]["positive_seeds"] == 1
    assert diff["d_score"]["ci95"] == pytest.approx(bootstrap_ci([-5.0, 1.5]))
    assert res["minus"]["policy"] == "dt" and res["policy"] == "lpt"
    text = (tmp_path / "c.md").read_text()
    assert "minus the second's (DT), paired by seed" in text and "score: -1.75" in text
    with pytest.raises(SystemExit):
        sweep_contrast.main([*map(str, lpt), "--minus", str(dt[0])])
    assert "--minus needs as many sweeps as the first group: 2 against 1" in capsys.readouterr().err
    short = write_sweep(tmp_path / "short.json", [("0", 0.0, None, 1.0, [True]), ("data_max", 52.0, None, 2.0, [True])],
                        policy="dt")
    with pytest.raises(SystemExit):
        sweep_contrast.main([str(lpt[0]), "--minus", str(short)])
    assert "pair sweeps of the same starts" in capsys.readouterr().err
