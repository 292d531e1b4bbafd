"""Two CPU processes (gloo) each see half of the sequences; the merged metrics must equal one
process over all of them."""

import json
import os
import socket

import numpy as np
import pytest
import torch.distributed as dist
import torch.multiprocessing as mp

from cam4docc.io import FREE, SparseFrames
from cam4docc.metrics import VPQ, OccupancyIoU

SHAPE = (8, 6, 4)
NUM_FUTURE = 2
NUM_SEQUENCES = 5


def make_sequences():
    """Random task-3 labels/predictions and instances, deterministic."""
    rng = np.random.default_rng(11)
    sequences = []
    for _ in range(NUM_SEQUENCES):
        gt = rng.choice(np.array([0, 1, 2, 255], np.uint8), size=(NUM_FUTURE + 1,) + SHAPE, p=[0.5, 0.2, 0.2, 0.1])
        pred = np.where(rng.random(gt.shape) < 0.7, np.where(gt == 255, 0, gt), rng.integers(0, 3, gt.shape)).astype(
            np.uint8
        )
        gt_inst = np.zeros(gt.shape, np.int64)
        pred_inst = np.zeros(gt.shape, np.int64)
        gt_inst[:, :4] = 1
        gt_inst[:, 4:] = 2
        pred_inst[:, : 4 + rng.integers(-1, 2)] = 5
        pred_inst[:, 6:] = rng.integers(6, 8)
        sequences.append((gt, pred, gt_inst, pred_inst))
    return sequences


def feed(iou: OccupancyIoU, vpq: VPQ, sequences) -> None:
    for gt, pred, gt_inst, pred_inst in sequences:
        iou.update(SparseFrames.from_dense(gt, "label", FREE), SparseFrames.from_dense(pred, "label", FREE))
        vpq.update(SparseFrames.from_dense(gt_inst, "instance", 0), SparseFrames.from_dense(pred_inst, "instance", 0))


def _worker(rank: int, world_size: int, port: int, out_dir: str) -> None:
    os.environ["MASTER_ADDR"] = "127.0.0.1"
    os.environ["MASTER_PORT"] = str(port)
    dist.init_process_group("gloo", rank=rank, world_size=world_size)
    try:
        iou, vpq = OccupancyIoU(3, NUM_FUTURE), VPQ(NUM_FUTURE)
        feed(iou, vpq, make_sequences()[rank::world_size])  # uneven split: 3 + 2 sequences
        result = {"iou": iou.compute(), "vpq": vpq.compute()}
        with open(os.path.join(out_dir, f"rank{rank}.json"), "w") as handle:
            json.dump(result, handle)
    finally:
        dist.destroy_process_group()


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.mark.skipif(not dist.is_available() or not dist.is_gloo_available(), reason="needs torch.distributed gloo")
def test_two_process_merge_equals_single_process(tmp_path):
    mp.spawn(_worker, args=(2, _free_port(), str(tmp_path)), nprocs=2, join=True)
    iou, vpq = OccupancyIoU(3, NUM_FUTURE), VPQ(NUM_FUTURE)
    feed(iou, vpq, make_sequences())
    single = json.loads(json.dumps({"iou": iou.compute(), "vpq": vpq.compute()}))
    assert single["iou"]["sequences"] == NUM_SEQUENCES
    assert single["vpq"]["VPQ"] is not None and 0 < single["vpq"]["VPQ"] < 100
    for rank in range(2):
        merged = json.loads((tmp_path / f"rank{rank}.json").read_text())
        assert merged["iou"] == single["iou"]
        assert merged["vpq"]["VPQ_counts"]["TP"] == single["vpq"]["VPQ_counts"]["TP"]
        assert merged["vpq"]["VPQ"] == pytest.approx(single["vpq"]["VPQ"], rel=1e-12)
