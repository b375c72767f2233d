"""examples/lpt_connect_four.py end to end in a tiny configuration: data -> discrete LPT -> games -> table."""
import json

import pytest
from _examples import load_example

pytest.importorskip("transformers")  # the DT baseline runs in the same script

example = load_example("lpt_connect_four")


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    root, out = tmp_path_factory.mktemp("minari"), tmp_path_factory.mktemp("run")
    result = example.main(["--steps", "2000", "--root", str(root), "--out", str(out), "--workers", "1",
                           "--train-steps", "30", "--games", "20", "--n-envs", "20", "--seeds", "0", "--quiet"])
    return root, out, result


def test_smoke_run_writes_table(smoke):
    _, out, result = smoke
    table = (out / "results.md").read_text()
    assert "| LPT |" in table and "| specialised |" in table and "| optimal (eps=0.01) |" in table
    assert "| DT |" in table and "| DT (sampled) |" in table
    assert "| LPT (y=-1) |" in table and "| LPT (y=+0) |" in table  # the default target sweep, same model
    payload = json.loads((out / "results.json").read_text())
    assert payload["dataset"] == "torchrl_lpt/connect-four-v0" and payload["target_return"] == 1.0
    assert payload["train_steps"] == 30 and payload["games"] == 20 and payload["dataset_steps"] >= 2000
    lpt = payload["per_seed"]["0"]["scores"]["LPT"]
    assert len(lpt["returns"]) == 20 and set(lpt["returns"]) <= {-1.0, 0.0, 1.0}
    assert -1.0 <= payload["aggregate"]["LPT"]["return_mean"] <= 1.0
    w, d, l = (payload["aggregate"]["LPT"][f"{k}_mean"] for k in ("win", "draw", "loss"))
    assert w + d + l == pytest.approx(1.0)
    assert (out / "seed0" / "checkpoint.pt").is_file() and (out / "seed0" / "dt.pt").is_file()
    assert payload["dt"]["context_length"] == 4 and payload["dt"]["train_steps"] == 30  # matched to LPT
    assert result["table"] == table.rstrip("\n")


def test_lpt_conditioned_on_a_win_beats_the_specialised_player(smoke):
    # Seeded, so deterministic: after 30 steps LPT (y=1) already follows the optimal player's
    # winning lines of the data; the specialised player's -0.6ish comes from the opponent's luck.
    _, out, _ = smoke
    agg = json.loads((out / "results.json").read_text())["aggregate"]
    assert agg["LPT"]["return_mean"] > agg["specialised"]["return_mean"]


def test_reuses_the_stored_dataset(smoke, capsys):
    root, _, _ = smoke
    args = example.parse_args(["--steps", "2000", "--root", str(root), "--workers", "1"])
    dataset = example.load_dataset(args)
    assert "reusing torchrl_lpt/connect-four-v0" in capsys.readouterr().out
    assert dataset.discrete and dataset.action_dim == 7 and dataset.obs_dim == 84


def test_bad_override_is_rejected():
    with pytest.raises(SystemExit):
        example.parse_args(["hidden"])


def test_train_steps_set_lpt_and_the_matched_dt_and_zero_means_zero(capsys):
    # --train-steps 0 is a run with LPT untrained: the budget is 0, not the config's default
    for steps in (0, 7):
        cfg, dt_cfg = example.make_config(example.parse_args(["--train-steps", str(steps)]))
        assert cfg.train_steps == steps and dt_cfg.train_steps == steps
    cfg, dt_cfg = example.make_config(example.parse_args(["--train-steps", "7", "dt.train_steps=3"]))
    assert (cfg.train_steps, dt_cfg.train_steps) == (7, 3)
    with pytest.raises(SystemExit):
        example.parse_args(["--train-steps", "-1"])
    assert "--train-steps must be >= 0" in capsys.readouterr().err


def test_a_target_outside_the_game_outcomes_is_rejected(capsys):
    with pytest.raises(SystemExit):
        example.parse_args(["--sweep-targets", "-1", "2"])
    err = capsys.readouterr().err
    assert "[-1, 1]" in err and "2.0" in err


def test_the_sweep_can_be_turned_off():
    assert example.parse_args(["--sweep-targets"]).sweep_targets == []
    assert example.parse_args([]).sweep_targets == [-1.0, 0.0]
