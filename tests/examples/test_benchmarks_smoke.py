"""The benchmark suite runs end to end on a tiny model (in-process, seconds) and writes its summary."""
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # benchmarks/ lives at the repo root
from benchmarks.run import main  # noqa: E402


def test_benchmark_suite_smoke(tmp_path):
    result = main(["--smoke", "--out", str(tmp_path)])
    assert (tmp_path / "smoke.md").read_text().startswith("# LPT benchmarks")
    data = json.loads((tmp_path / "smoke.json").read_text())
    assert set(data["raw"]) == {"train", "scaling", "plan_act", "profile", "kernels"}
    train = {r["generator"] for r in result["raw"]["train"]}
    assert {"ours", "dense-sdpa"} <= train
    assert all(r["wall_s"] > 0 and r["peak_rss_mb"] > 0 for r in result["raw"]["train"])
    targets = [row[0] for row in data["targets"]]
    assert any("training" in t for t in targets) and any("acting" in t for t in targets)
    assert any("z inference" in t for t in targets)


def test_memory_benchmark_runs_every_option_on_the_tiny_model(tmp_path):
    result = main(["--smoke", "--only", "memory", "--out", str(tmp_path)])
    rows = result["raw"]["memory"]
    assert [(r.get("langevin_chunk"), r.get("activation_checkpoint", False)) for r in rows] == [
        (None, False), (1, False), (None, True), (1, True)]  # chunk = batch // 4 of the smoke batch (2)
    assert all(r["cpu_s"] > 0 and r["peak_rss_mb"] > 0 for r in rows)


@pytest.mark.slow
def test_memmap_benchmark_samples_the_same_rows_from_disk_and_memory():
    from benchmarks.bench_memmap import main as bench_memmap

    table = bench_memmap(["--n-traj", "20", "--horizon", "30", "--batches", "2"])
    checksums = {row[0]: row[-1] for row in table.rows}
    assert checksums["in memory (from_episodes)"] == checksums["on disk (from_memmap)"] != "-"


@pytest.mark.slow
def test_ddp_benchmark_runs_one_and_two_processes():
    from benchmarks.bench_ddp import main as bench_ddp

    table = bench_ddp(["--steps", "2", "--rounds", "1"])
    assert [row[1] for row in table.rows] == ["1", "2"]


@pytest.mark.slow  # four fresh interpreters and a git worktree: ~50 s
def test_compare_times_the_tree_against_a_ref_and_prints_the_ratios(tmp_path, capsys):
    """benchmarks/compare.py checks a ref out into a temporary worktree, runs both sides in fresh processes and
    prints the ratio table (no timing assertions: the figures depend on the machine's load)."""
    import subprocess

    from benchmarks.compare import main as compare

    root = Path(__file__).resolve().parents[2]
    result = compare(["HEAD", "--smoke", "--rounds", "1", "--only", "train4,train16v,act1",
                      "--out", str(tmp_path / "cmp")])
    printed = capsys.readouterr().out
    assert "Working tree vs HEAD" in printed and "HEAD / tree" in printed
    figures = [row[0] for row in result["table"]]
    assert {"train4", "train16v", "act1"} == set(figures)
    assert any("peak RSS" in row[1] for row in result["table"])
    assert all(row[4].endswith("x") for row in result["table"])  # the ratio column
    assert (tmp_path / "cmp.md").read_text().count("|") > 10
    after = subprocess.run(["git", "worktree", "list"], cwd=root, capture_output=True, text=True).stdout
    assert "lpt-compare-" not in after  # the temporary worktree is gone (others may add their own meanwhile)
