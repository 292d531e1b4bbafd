"""The tiny OCFNet (cam4docc/configs/ocfnet/tiny.yaml, shrunk further: 16 x 32 images, two cameras, a
6.4 m grid) overfits one synthetic sequence: train -> checkpoint -> ``predict`` -> ``evaluate``,
task-1 IoU on that sequence > 70 % at the full grid, within a fixed number of CPU steps.

The thresholds hold on any x86 CPU, thread count and kernel choice: 50 steps at lr 0.03 end at a
point that tiny float differences move by several IoU points (AMD EPYC, 2 cores, torch 2.14.1,
trainer.seed 0-2 x torch.backends.mkldnn on/off at one thread, as the autouse fixture forces; seeds
0-1 at two threads, mkldnn on: IoU_c 77.9-84.7, IoU_f 79.3-85.6). Where the test was written it
scored just above 80; a fresh clone here scored IoU_c 79.61 against the old > 80. A model that has
not overfit fails by far: the
untrained one predicts no GMO (IoU 0), 15 steps reach IoU_c 59.1 / IoU_f 58.3 (seed 0), and
copying the present into the future (no motion learned) would give IoU_f about 47."""

from __future__ import annotations

import numpy as np
import torch
from test_data import CAMERAS, SPEED, make_built_root
from test_engine import ENGINE_GRID, single_thread  # noqa: F401  (autouse fixture)

from cam4docc import io
from cam4docc.config import load_section
from cam4docc.engine.config import load_experiment
from cam4docc.engine.evaluate import evaluate
from cam4docc.engine.module import default_model_and_loss
from cam4docc.engine.predict import predict
from cam4docc.engine.train import adopt_built_grid, train
from cam4docc.models import ModelConfig

STEPS = 50


def test_tiny_ocfnet_overfits_one_sequence(tmp_path):
    root = tmp_path / "built"
    # a box as tall as the grid, its faces on model-voxel (0.4 m) boundaries, moving 0.4 m a frame
    (sequence_id,) = make_built_root(root, num_sequences=1, grid=ENGINE_GRID, box_size=(1.6, 2.4, 1.6),
                                     source_hw=(24, 40))
    config = load_experiment("tiny", [
        "model.image_size=[16, 32]", f"model.cameras={list(CAMERAS)}", "model.num_past=1", "model.num_future=2",
        "model.voxel_factor=2", "model.depth_bins=[0.5, 8.5, 1.0]", "model.voxel_encoder_strides=[1, 1, 2, 2]",
        "data.workers=0", "data.augment=false", f"data.repeat={STEPS}", "trainer.max_epochs=1",
        "trainer.accelerator=cpu", "trainer.devices=1", "trainer.progress_bar=false", "trainer.limit_val_batches=0",
        "trainer.precise_bn_batches=2", "optim.lr=0.03", "optim.warmup_steps=5", "optim.min_lr_ratio=0.1",
    ])
    result = train(config, root, tmp_path / "run")
    assert result["status"] == "finished" and result["global_step"] == STEPS
    checkpoint = tmp_path / "run" / "checkpoints" / "last.ckpt"
    assert "state_dict" in torch.load(checkpoint, map_location="cpu", weights_only=True)

    predict(str(checkpoint), str(root), str(tmp_path / "pred"), split="train", workers=0)
    everything = predict(str(checkpoint), str(root), str(tmp_path / "all"), split=None, workers=0)  # (every split)
    assert everything["sequences"] == len(io.list_sequences(root)) > 1
    scores = evaluate(root, tmp_path / "pred", 1, split="train", progress=False)
    # measured IoU_c 77.9-84.7, IoU_f 79.3-85.6 (trainer.seed 0-2, 1/2 threads, mkldnn on/off, AMD EPYC):
    # margin 7.9; untrained 0, 15 steps 59.1
    assert scores["IoU_c"]["GMO"] > 70 and scores["IoU_f"]["GMO"] > 70, scores

    # the decision rule (model.logit_adjustment) replaced at prediction: a GMO logit lowered by a
    # constant keeps a subset of the GMO voxels, and the folder's config records the rule
    predict(str(checkpoint), str(root), str(tmp_path / "adjusted"), split="train", workers=0, logit_adjustment=1.0)
    assert load_section(ModelConfig, tmp_path / "adjusted" / "config.yaml", "model").logit_adjustment == 1.0
    adjusted = io.read_prediction(tmp_path / "adjusted", sequence_id)["occupancy"] == io.GMO
    plain = io.read_prediction(tmp_path / "pred", sequence_id)["occupancy"] == io.GMO
    assert not (adjusted & ~plain).any() and adjusted.sum() < plain.sum()

    # the forecast flow is in metres on predicted GMO voxels: the box moves +SPEED per frame, so
    # the backward centripetal flow averages to about -SPEED along x over the box
    forecast = io.read_prediction(tmp_path / "pred", sequence_id)
    labels = io.read_labels(root, sequence_id, 1)
    for t in (1, 2):
        flat, vectors = forecast["flow"][t]
        on_box = labels[t].reshape(-1)[flat] == io.GMO
        # the share of predicted GMO voxels on the box: measured 0.806-0.893 (same settings): margin 0.1;
        # 15 steps 0.57-0.60, untrained: no GMO voxel (NaN fails too)
        assert on_box.mean() > 0.7
        # measured 0.00007-0.058 m (same settings): margin 0.14; 15 steps 0.12-0.19
        assert abs(vectors[on_box, 0].mean() + SPEED) < 0.2


def test_tiny_ocfnet_bf16_mixed_precision_never_trains_on_nan(tmp_path):
    """bf16 autocast (the paper preset's precision; CPU autocast here). At this toy size the
    coarsest voxel level is 2 x 2 x 1 and bf16 gradients can overflow there: the engine must
    then skip the step (trainer.nonfinite=skip) and keep every weight finite."""
    torch.manual_seed(0)  # the model is built before train() seeds: fix its init, not the suite's RNG state
    root = tmp_path / "built"
    make_built_root(root, num_sequences=1, grid=ENGINE_GRID, box_size=(1.6, 2.4, 1.6), source_hw=(24, 40))
    config = load_experiment("tiny", [
        "model.image_size=[16, 32]", f"model.cameras={list(CAMERAS)}", "model.num_past=1", "model.num_future=2",
        "model.voxel_factor=2", "model.depth_bins=[0.5, 8.5, 1.0]", "data.workers=0", "trainer.max_steps=3",
        "trainer.accelerator=cpu", "trainer.devices=1", "trainer.progress_bar=false", "trainer.precision=bf16-mixed",
        "trainer.log_every_n_steps=1", "trainer.nonfinite=skip",
    ])
    model, loss = default_model_and_loss(adopt_built_grid(config, root))
    result = train(config, root, tmp_path / "run", model=model, loss=loss)
    assert result["global_step"] == 3 and result["status"] == "finished"
    assert all(torch.isfinite(p).all() for p in model.parameters())
    assert all(torch.isfinite(b).all() for b in model.buffers() if b.is_floating_point())
    assert np.isfinite(result["metrics"]["train/total"])
