"""Data-parallel training: two gloo processes (joined as torchrun would: RANK, WORLD_SIZE,
MASTER_ADDR / MASTER_PORT) train the same steps on the same samples as one process, to the
same losses and weights; only rank 0 writes the checkpoint, with both ranks' positions."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from gevbev_core.model.checkpoint import load_checkpoint
from gevbev_core.model.gevbev import GevBEV
from gevbev_core.train.loop import Ranks, TrainConfig, init_distributed, run
from gevbev_core.train.source import FolderSource
from gevbev_core.train.stage_one import StageOne
from tests.gevbev_core.train.tiny import tiny_model

CONFIG = TrainConfig(steps=3, batch_size=2, micro_batch=1, threads=1, log_every=1)


def _train(scene: Path, out: Path, ranks: Ranks) -> dict:
    torch.manual_seed(11)  # the same initial weights in every process
    stage = StageOne(GevBEV(tiny_model()))
    source = FolderSource(
        scene, stage.model.config, seed=2, workers=0, rank=ranks.rank, world_size=ranks.world_size
    )
    return run(stage, source, out, CONFIG, ranks=ranks, log=lambda _: None)


def _rank(rank: int, port: int, scene: Path, out: Path, results: Path) -> None:
    os.environ.update(
        RANK=str(rank), WORLD_SIZE="2", LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
    )  # fmt: skip
    ranks = init_distributed("cpu")
    try:
        res = _train(scene, out, ranks)
        torch.save(res["history"], results / f"rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_two_gloo_processes_train_as_one(scene: Path, tmp_path: Path) -> None:
    one = _train(scene, tmp_path / "one.pt", Ranks())
    out = tmp_path / "ddp.pt"
    mp.spawn(_rank, args=(_free_port(), scene, out, tmp_path), nprocs=2, join=True)
    h0, h1 = (torch.load(tmp_path / f"rank{r}.pt") for r in (0, 1))
    losses = [[h["loss"] for h in hist] for hist in (one["history"], h0, h1)]
    assert len(losses[0]) == 3
    np.testing.assert_allclose(losses[1], losses[0], rtol=1e-4)
    assert losses[2] == losses[1]  # the logged terms are reduced over the ranks
    state = torch.load(out, weights_only=False)
    assert state["world_size"] == 2 and [s["position"] for s in state["sources"]] == [3, 3]
    a = load_checkpoint(tmp_path / "one.pt")[0].named_parameters()
    b = dict(load_checkpoint(out)[0].named_parameters())
    for name, value in a:
        torch.testing.assert_close(b[name], value, rtol=1e-3, atol=1e-5, msg=name)
