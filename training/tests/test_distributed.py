"""Data-parallel training (training/distributed.py): `torchrun --nproc_per_node 2 -m training.train`
on the CPU (gloo) gives the weights of one process at the same global batch, batch norm and
dropout included; rank 0 alone writes the checkpoints and the log."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

from training import distributed, train
from training.data import layout_for, write_synthetic_dataset

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
ARGS = ["--model", "smanet", "--which", "furniture", "--batch", "8", "--limit", "24", "--val-limit", "8",
        "--threads", "1", "--grid", "16", "--epochs", "2", "--device", "cpu"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("dist")
    layout = layout_for("furniture")
    write_synthetic_dataset(str(root / "train"), layout, per_class=3, seed=21, n_points=256)
    write_synthetic_dataset(str(root / "val"), layout, per_class=1, seed=22, n_points=256, scanned_fraction=1.0)
    return str(root / "train"), str(root / "val")


def _torchrun(nproc: int, data: str, val: str, out: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nnodes", "1",
           "--nproc_per_node", str(nproc), "-m", "training.train", "--data", data, "--val", val, "--out", out, *ARGS]
    return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)


def _weights(out: str) -> dict[str, torch.Tensor]:
    return torch.load(os.path.join(out, "last.pt"), map_location="cpu", weights_only=True)["model"]


@pytest.mark.slow
def test_two_processes_give_the_weights_of_one(tiny, tmp_path):
    data, val = tiny
    one, two = str(tmp_path / "one"), str(tmp_path / "two")
    assert train.main(["--data", data, "--val", val, "--out", one, *ARGS]) == 0
    run = _torchrun(2, data, val, two)
    assert run.returncode == 0, run.stderr[-3000:]
    w1, w2 = _weights(one), _weights(two)
    assert w1.keys() == w2.keys()
    config = torch.load(os.path.join(one, "last.pt"), map_location="cpu", weights_only=True)["config"]
    start = train.build_model(config).state_dict()
    # Summed in another order, a gradient the loss barely depends on (a bias before a batch
    # norm, a kernel tap that sees only padding) is float noise, and Adam turns its sign into a
    # full step: a few elements differ, a running mean follows its layer's bias. All others
    # must agree; a per-rank batch norm or per-rank means move most of them.
    total = off = moved = 0
    for k, v in w1.items():
        if not v.dtype.is_floating_point:
            assert torch.equal(v, w2[k]), k  # num_batches_tracked: 6 steps on both
        elif not k.endswith("running_mean"):
            total += v.numel()
            off += int((~torch.isclose(v, w2[k], rtol=1e-4, atol=2e-6)).sum())
            moved += not torch.allclose(v, start[k])
    assert off < 0.01 * total, f"{off} of {total} weights differ"  # measured: 0.17% (per-rank batch norm: 99%)
    assert moved > len(w1) // 2, "training did not move the weights"
    with open(os.path.join(two, "train.log"), encoding="utf-8") as fh:
        log = fh.read()
    assert log.count("epoch 2/2") == 1  # one writer
    assert not os.path.exists(os.path.join(two, "last.pt.tmp"))


def test_a_batch_that_does_not_split_is_refused(tiny, tmp_path):
    data, val = tiny
    d = distributed.Dist(rank=0, world=3)
    args = train.parse_args(["--data", data, "--val", val, "--out", str(tmp_path / "x"), *ARGS])
    assert train._train(args, d) == 2
    with open(tmp_path / "x" / "train.log", encoding="utf-8") as fh:
        assert "does not split over 3 processes" in fh.read()


def test_dropout_masks_of_the_ranks_make_the_global_one():
    x = torch.ones(6, 5)
    torch.manual_seed(3)
    whole = distributed.RankDropout(0.5, 0, 1).train()(x)
    parts = []
    for r in range(2):
        torch.manual_seed(3)
        parts.append(distributed.RankDropout(0.5, r, 2).train()(x[r::2]))
    assert torch.equal(whole[0::2], parts[0]) and torch.equal(whole[1::2], parts[1])
    assert 0 < int((whole == 0).sum()) < whole.numel()


@pytest.mark.slow
def test_gpu_script_trains_on_the_cpu_where_there_is_no_gpu(tiny, tmp_path):
    data, val = tiny
    out = str(tmp_path / "gpu")
    args = ARGS[:ARGS.index("--epochs")] + ["--epochs", "1"]  # the device is the script's choice
    run = subprocess.run(["bash", os.path.join(REPO, "scripts", "train_gpu.sh"), "--data", data, "--val", val,
                          "--out", out, *args], cwd=REPO, capture_output=True, text=True, timeout=300,
                         env=dict(os.environ, PYTHON=sys.executable))
    assert run.returncode == 0, run.stderr[-3000:]
    on_gpu = torch.cuda.is_available()
    assert ("CUDA device(s)" in run.stdout) if on_gpu else ("no CUDA device here" in run.stderr)
    assert torch.load(os.path.join(out, "last.pt"), map_location="cpu", weights_only=True)["epoch"] == 1
