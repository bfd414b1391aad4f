from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap

import pytest
import torch
from torch import nn

from mgpp.train.checkpoint import load_checkpoint
from mgpp.train.distributed import (
    DistInfo,
    all_reduce_mean,
    barrier,
    cleanup,
    init_distributed,
    is_main,
    wrap_ddp,
)

STEPS = 4
BATCH = 3  # per rank
LR = 0.1

# Run by torchrun on each rank: a tiny linear model in DDP, each rank on its slice of a fixed global batch.
WORKER = textwrap.dedent(
    """
    import json, sys
    import torch
    from torch import nn
    from mgpp.train.checkpoint import save_checkpoint
    from mgpp.train.distributed import all_reduce_mean, barrier, cleanup, init_distributed, is_main, wrap_ddp

    steps, batch, lr, out = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
    info = init_distributed("cpu")
    torch.manual_seed(0)  # same init on every rank (DDP also broadcasts rank 0's at wrap time)
    model = wrap_ddp(nn.Linear(4, 2), info)
    opt = torch.optim.SGD(model.parameters(), lr=lr)
    data = torch.Generator().manual_seed(1)
    for _ in range(steps):
        x = torch.randn(info.world_size * batch, 4, generator=data)  # the global batch
        y = torch.randn(info.world_size * batch, 2, generator=data)
        lo = info.rank * batch
        loss = nn.functional.mse_loss(model(x[lo : lo + batch]), y[lo : lo + batch])
        opt.zero_grad()
        loss.backward()
        opt.step()
    result = {
        "rank": info.rank,
        "world_size": info.world_size,
        "distributed": info.distributed,
        "main": is_main(info),
        "mean_rank": all_reduce_mean(float(info.rank), info),
        "mean_tensor": all_reduce_mean(torch.tensor(2.0 * info.rank), info),
        "params": [p.detach().double().flatten().tolist() for p in model.module.parameters()],
    }
    if is_main(info):  # only rank 0 writes; the DDP wrapper is unwrapped on save
        save_checkpoint(f"{out}/run", steps, model, opt, {"world_size": info.world_size})
    barrier(info)
    with open(f"{out}/rank{info.rank}.json", "w") as f:
        json.dump(result, f)
    del model, opt  # the DDP wrapper holds the process group (see cleanup)
    cleanup(info)
    """
)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def single_process_params() -> list[list[float]]:
    """The same training on the concatenated batch in one process."""
    torch.manual_seed(0)
    model = nn.Linear(4, 2)
    opt = torch.optim.SGD(model.parameters(), lr=LR)
    data = torch.Generator().manual_seed(1)
    for _ in range(STEPS):
        x = torch.randn(2 * BATCH, 4, generator=data)
        y = torch.randn(2 * BATCH, 2, generator=data)
        loss = nn.functional.mse_loss(model(x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return [p.detach().double().flatten().tolist() for p in model.parameters()]


def test_two_process_gloo_ddp_matches_single_process(tmp_path):
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
    env["OMP_NUM_THREADS"] = "1"  # two ranks on two cores
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node",
        "2",
        "--nnodes",
        "1",
        "--master_addr",
        "127.0.0.1",
        "--master_port",
        str(free_port()),
        str(script),
        *map(str, (STEPS, BATCH, LR, tmp_path)),
    ]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in (0, 1)]

    assert [r["rank"] for r in results] == [0, 1]
    assert all(r["world_size"] == 2 and r["distributed"] for r in results)
    assert [r["main"] for r in results] == [True, False]
    assert all(
        r["mean_rank"] == pytest.approx(0.5) and r["mean_tensor"] == pytest.approx(1.0) for r in results
    )

    expected = single_process_params()
    torch.manual_seed(0)
    initial = [p.detach().double().flatten().tolist() for p in nn.Linear(4, 2).parameters()]
    for r in results:
        for got, want, init in zip(r["params"], expected, initial, strict=True):
            assert torch.allclose(torch.tensor(got), torch.tensor(want), rtol=0, atol=1e-6)
            assert not torch.allclose(torch.tensor(got), torch.tensor(init), atol=1e-3)  # it did train
    assert results[0]["params"] == results[1]["params"]  # bit-identical across ranks

    plain = nn.Linear(4, 2)
    assert load_checkpoint(tmp_path / "run", plain, restore_rng=False)["step"] == STEPS
    for got, want in zip(plain.parameters(), results[0]["params"], strict=True):
        assert got.detach().double().flatten().tolist() == want


def test_single_process_without_torchrun(monkeypatch):
    for var in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        monkeypatch.delenv(var, raising=False)
    info = init_distributed("cpu")
    assert info == DistInfo(rank=0, world_size=1, local_rank=0, device=torch.device("cpu"))
    assert not info.distributed and is_main(info)
    assert not torch.distributed.is_initialized()
    assert all_reduce_mean(torch.tensor(1.5), info) == 1.5
    assert all_reduce_mean(2, info) == 2.0
    model = nn.Linear(2, 2)
    assert wrap_ddp(model, info) is model
    barrier(info)
    cleanup(info)


def test_bad_environment_and_values(monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "two")
    with pytest.raises(ValueError, match="WORLD_SIZE"):
        init_distributed("cpu")
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "2")
    with pytest.raises(ValueError, match="RANK"):
        init_distributed("cpu")
    monkeypatch.setenv("RANK", "1")
    monkeypatch.delenv("MASTER_ADDR", raising=False)
    monkeypatch.delenv("MASTER_PORT", raising=False)
    with pytest.raises(ValueError, match="MASTER_ADDR"):
        init_distributed("cpu")
    with pytest.raises(ValueError, match="value: expected a scalar"):
        all_reduce_mean(torch.ones(3), DistInfo())
    if not torch.cuda.is_available():
        monkeypatch.setenv("WORLD_SIZE", "1")
        monkeypatch.setenv("RANK", "0")
        with pytest.raises(ValueError, match="device"):
            init_distributed("cuda")
