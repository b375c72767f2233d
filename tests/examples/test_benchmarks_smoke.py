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
