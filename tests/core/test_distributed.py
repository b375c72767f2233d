"""Data-parallel training (torch.distributed, gloo, 2 processes on the CPU) against one process.

One torchrun launch of tests/_ddp_worker.py (module fixture) trains 3 steps on 2 ranks; the
tests then check its records against a single-process computation in this process.
"""
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict

from torchrl_lpt import LPTLoss
from torchrl_lpt.distributed import DataParallel
from torchrl_lpt.serialization import safe_load
from torchrl_lpt.checkpoint import read_checkpoint
from torchrl_lpt.factory import build_loss, dataset_spec
from torchrl_lpt.train import train

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _ddp_worker as worker  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def two_ranks(tmp_path_factory):
    out = tmp_path_factory.mktemp("ddp")
    torch.save({"weights": torch.zeros(2)}, out / "foreign.pt")
    train(worker.dataset(), worker.CFG, steps=2, seed=worker.SEED, checkpoint=out / "one.pt", progress=False)
    (out / "one_at_step_2.pt").write_bytes((out / "one.pt").read_bytes())  # the ranks resume one.pt, then save it
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=os.pathsep.join(
        [str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]))
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           str(ROOT / "tests" / "_ddp_worker.py"), str(out)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    ranks = [torch.load(out / f"rank{r}.pt", weights_only=True) for r in range(2)]  # the worker's records
    return out / "checkpoint.pt", ranks


def _union(records) -> TensorDict:
    """The ranks' batches as one batch, padded to the longest, each row's chain set to the z0 its rank sampled."""
    T = max(r["sample"]["observation"].shape[1] for r in records)

    def cat(key):
        parts = [r["sample"][key] for r in records]
        if key in ("observation", "action", "mask"):
            parts = [F.pad(p, (0, 0, 0, T - p.shape[1])) if p.ndim == 3 else F.pad(p, (0, T - p.shape[1]))
                     for p in parts]
        return torch.cat(parts)

    td = TensorDict({k: cat(k) for k in ("observation", "action", "mask", "return")}, batch_size=[4])
    td["z0_chain"] = torch.cat([r["z0"] for r in records])
    td["z0_chain_valid"] = torch.ones(4, dtype=torch.bool)
    return td


def test_step_gradient_equals_one_process_on_the_union_of_the_batches(two_ranks):
    _, ranks = two_ranks
    assert [len(r["records"]) for r in ranks] == [worker.STEPS] * 2
    assert all(r["records"][0]["sample"].shape == (2,) for r in ranks)  # global batch 4 = 2 per rank
    torch.manual_seed(worker.SEED)  # train() seeds the same way before building the model
    ref = build_loss(dataset_spec(worker.dataset()), worker.CFG)
    ref.langevin_steps_persistent = 0  # the posterior samples are the ranks' z0, given as chains
    ref.train()
    out = ref(_union([r["records"][0] for r in ranks]))
    torch.testing.assert_close(out["z0"], torch.cat([r["records"][0]["z0"] for r in ranks]), rtol=0, atol=0)
    (out["loss_action"] + out["loss_return"]).backward()
    got = ranks[0]["grads"]
    assert got.keys() == dict(ref.named_parameters()).keys()
    for k, p in ref.named_parameters():
        torch.testing.assert_close(got[k], p.grad, rtol=1e-4, atol=1e-6, msg=k)
    # the two halves differ: a rank's own gradient alone would not pass
    assert not torch.equal(ranks[0]["records"][0]["sample"]["index"], ranks[1]["records"][0]["sample"]["index"])


def test_each_rank_samples_its_own_shard_and_the_replicas_stay_equal(two_ranks):
    _, ranks = two_ranks
    for r in ranks:
        rows = torch.cat([rec["sample"]["index"] for rec in r["records"]])
        assert (rows % 2 == r["rank"]).all(), rows
    a, b = ranks[0]["state"], ranks[1]["state"]
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)


def test_chains_written_on_every_rank_are_in_the_checkpoint(two_ranks):
    ckpt, ranks = two_ranks
    state = read_checkpoint(ckpt, resume=True)
    chains = state["chains"]
    assert state["step"] == worker.STEPS and state["extra"]["world_size"] == 2
    written = {}  # row -> the z0 values written there by the last step that sampled it
    for r in ranks:
        for rec in r["records"]:
            index = rec["sample"]["index"]
            for i in index.unique().tolist():
                written[i] = rec["z0"][index == i]
    assert {i % 2 for i in written} == {0, 1}  # both ranks wrote chains
    assert chains["z0_chain_valid"].nonzero().flatten().tolist() == sorted(written)
    for i, values in written.items():
        assert any(torch.equal(chains["z0_chain"][i], v) for v in values), i
    # rank 1's own rows, as it holds them, are what the checkpoint has
    own = torch.arange(1, len(worker.LENGTHS), 2)
    torch.testing.assert_close(ranks[1]["chains"]["z0_chain"][own], chains["z0_chain"][own], rtol=0, atol=0)
    torch.testing.assert_close(ranks[0]["chains"]["z0_chain"], chains["z0_chain"], rtol=0, atol=0)


def test_resume_with_one_process_continues_with_the_same_chains(two_ranks, tmp_path, monkeypatch):
    ckpt, _ = two_ranks
    saved = read_checkpoint(ckpt, resume=True)
    copy = tmp_path / "checkpoint.pt"
    copy.write_bytes(ckpt.read_bytes())
    seen = []
    forward = LPTLoss.forward

    def recording_forward(self, td):
        seen.append(td.select("index", "z0_chain", "z0_chain_valid").clone())
        return forward(self, td)

    monkeypatch.setattr(LPTLoss, "forward", recording_forward)
    result = train(worker.dataset(), worker.CFG, steps=worker.STEPS + 2, seed=worker.SEED, checkpoint=copy,
                   resume=True, progress=False)
    assert result.step == worker.STEPS + 2 and len(seen) == 2
    first = seen[0]  # the first resumed step starts every sampled chain from the checkpoint
    index = first["index"]
    torch.testing.assert_close(first["z0_chain"], saved["chains"]["z0_chain"][index], rtol=0, atol=0)
    assert torch.equal(first["z0_chain_valid"], saved["chains"]["z0_chain_valid"][index])
    assert saved["chains"]["z0_chain_valid"][index].any()
    untouched = torch.ones(len(worker.LENGTHS), dtype=torch.bool)
    untouched[torch.cat([s["index"] for s in seen])] = False
    now = result.chains()
    torch.testing.assert_close(now["z0_chain"][untouched], saved["chains"]["z0_chain"][untouched], rtol=0, atol=0)
    assert now["z0_chain_valid"].sum() >= saved["chains"]["z0_chain_valid"].sum()


def test_ctrl_c_on_one_rank_stops_both_and_the_resume_continues_exactly(two_ranks):
    ckpt, ranks = two_ranks
    # the signal came during rank 0's step-3 evaluation: step 4's all-reduce carries it to rank 1
    for r in ranks:
        assert r["stopped"] == f"training interrupted after step 4 of {worker.LONG}; checkpoint saved to " \
                               f"{ckpt.parent / 'interrupted.pt'}"
    (a, chains_a), (b, chains_b) = ranks[0]["resumed"], ranks[0]["straight"]  # rank 0 holds every chain
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)
    torch.testing.assert_close(chains_a["z0_chain"], chains_b["z0_chain"], rtol=0, atol=0)
    assert torch.equal(chains_a["z0_chain_valid"], chains_b["z0_chain_valid"])


def test_a_one_process_checkpoint_resumes_on_two_ranks_with_its_chains(two_ranks):
    ckpt, ranks = two_ranks
    saved = safe_load(ckpt.parent / "one_at_step_2.pt")
    assert saved["step"] == 2 and saved["extra"].get("world_size") is None  # written by one process
    assert safe_load(ckpt.parent / "one.pt")["extra"]["world_size"] == 2
    for r in ranks:
        step, batches = r["from_one"]
        assert step == 3 and len(batches) == 1  # one step more, from step 2
        first = batches[0]
        assert (first["index"] % 2 == r["rank"]).all()
        torch.testing.assert_close(first["z0_chain"], saved["chains"]["z0_chain"][first["index"]], rtol=0, atol=0)
        assert torch.equal(first["z0_chain_valid"], saved["chains"]["z0_chain_valid"][first["index"]])
    assert any(r["from_one"][1][0]["z0_chain_valid"].any() for r in ranks)


def test_a_foreign_checkpoint_read_on_rank_0_is_an_error_on_every_rank(two_ranks):
    _, ranks = two_ranks
    messages = [r["foreign"] for r in ranks]
    assert messages[0] == messages[1]
    assert messages[0] is not None and "is not a torchrl_lpt training checkpoint: it lacks ['model'" in messages[0]


# ------------------------------------------------------------------ shards, without a process group
def test_shards_partition_the_trajectories_and_samplers_stay_in_theirs():
    ds = worker.dataset()
    ranks = [DataParallel(r, 3) for r in range(3)]
    rows = torch.cat([dp.owned_rows(len(ds)) for dp in ranks])
    assert sorted(rows.tolist()) == list(range(len(ds)))
    for dp in ranks:
        for kind in ("uniform", "length"):
            rb = ds.replay_buffer(5, sampler=dp.sampler(ds, kind), latent_shape=(2, 8))
            drawn = torch.cat([rb.sample()["index"] for _ in range(20)])
            assert set(drawn.tolist()) <= set(dp.owned_rows(len(ds)).tolist())


def test_bad_data_parallel_settings_are_refused_before_any_work(tmp_path):
    with pytest.raises(ValueError, match="batch_size 4 is the global batch of 3 ranks and must be a multiple"):
        DataParallel(0, 3).local_batch_size(4)
    with pytest.raises(ValueError, match="2 trajectories cannot be sharded over 3 ranks"):
        DataParallel(0, 3).owned_rows(2)
    with pytest.raises(ValueError, match="samples shards with 'uniform' or 'length'"):
        DataParallel(0, 2).sampler(worker.dataset(), "prioritized")
    ckpt = tmp_path / "checkpoint.pt"
    with pytest.raises(ValueError, match="data_parallel=True but this process is alone"):
        train(worker.dataset(), worker.CFG, steps=1, checkpoint=ckpt, data_parallel=True, progress=False)
    assert not ckpt.exists()


def test_world_size_without_a_rendezvous_is_a_clear_error(monkeypatch):
    from torchrl_lpt.distributed import setup

    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "0")
    monkeypatch.delenv("MASTER_ADDR", raising=False)
    with pytest.raises(RuntimeError, match="WORLD_SIZE=2 but MASTER_ADDR is not set: launch with torchrun"):
        setup()
