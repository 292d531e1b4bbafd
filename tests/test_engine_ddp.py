"""Two-process DDP on CPU (gloo), launched with torchrun as docs/training.md documents: one
training step runs and both replicas end with the same parameters although each saw a
different sequence."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import torch
from test_data import make_built_root
from test_engine import ENGINE_GRID

SCRIPT = """
import os, sys
sys.path.insert(0, {tests!r})
import torch
from test_engine import ContractLoss, ContractModel, engine_config
from cam4docc.engine.train import train

config = engine_config("trainer.devices=2", "trainer.strategy=ddp", "trainer.max_steps=2", "trainer.max_epochs=5")
torch.manual_seed(int(os.environ["RANK"]))  # different initial weights: DDP must broadcast rank 0's
model = ContractModel(config)
result = train(config, {root!r}, {out!r}, model=model, loss=ContractLoss())
state = {{k: v.detach().clone() for k, v in model.state_dict().items()}}
torch.save({{"state": state, "result": result}}, os.path.join({out!r}, "rank" + os.environ["RANK"] + ".pt"))
"""


def test_two_process_ddp_keeps_replicas_equal(tmp_path):
    root = tmp_path / "built"
    make_built_root(root, num_sequences=2, grid=ENGINE_GRID, box_size=(2.0, 2.4, 1.2))
    out = tmp_path / "run"
    out.mkdir()
    script = tmp_path / "ddp_step.py"
    script.write_text(SCRIPT.format(tests=str(Path(__file__).parent), root=str(root), out=str(out)))
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": "", "OMP_NUM_THREADS": "1"}
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node=2", str(script)]
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    ranks = [torch.load(out / f"rank{r}.pt", weights_only=True) for r in (0, 1)]
    assert all(r["result"]["world_size"] == 2 and r["result"]["global_step"] == 2 for r in ranks)
    for key, value in ranks[0]["state"].items():
        assert torch.equal(value, ranks[1]["state"][key]), key
    assert ranks[0]["state"]["occupancy"].abs().sum() > 0  # it trained (initial logits are zero)
    assert (out / "result.json").is_file() and (out / "checkpoints" / "last.ckpt").is_file()
