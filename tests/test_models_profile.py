"""`cam4docc profile`: the command runs for the tiny preset (training step included) and its
counts are real (checked against hand formulas and the real model)."""

import json

import torch

from cam4docc.cli import main
from cam4docc.engine.profile import synthetic_batch
from cam4docc.models import build_model, load_model_config


def test_profile_command_runs_for_tiny_and_counts_are_real(tmp_path, capsys):
    out = tmp_path / "profile.json"
    assert main(["profile", "--config", "tiny", "--threads", "1", "--json", str(out)]) == 0
    printed = capsys.readouterr().out.strip().splitlines()
    assert printed[-1].startswith("tiny_gflops_torch: ") and printed[-1].endswith(" GFLOPs")
    report = json.loads(out.read_text())
    cfg = load_model_config("tiny")
    assert report["config_name"] == "tiny" and report["config"]["image_encoder"] == cfg.image_encoder
    assert 0 < report["gflops_vs_paper_preset"] < 0.01
    step = report["train_step"]
    # peak (ru_maxrss) vs the RSS read from /proc/self/statm before the step: the kernel batches RSS
    # counts per thread (up to 64 pages each), so the two can disagree by a few hundred KiB per thread;
    # 4 MiB holds for 16 threads (it failed once at an exact >= under load)
    assert step["seconds_wall"] > 0 and step["seconds_cpu"] > 0 and step["rss_before_mib"] > 0
    assert step["peak_rss_mib"] >= step["rss_before_mib"] - 4
    assert step["threads"] == 1 and step["loss"] == step["loss"]  # not NaN

    assert report["parameters"] == sum(p.numel() for p in build_model(cfg).parameters())
    # occupancy head: two 1 x 1 x 1 convs per output frame and voxel, 2 FLOPs per multiply-add
    voxels, c = cfg.voxel_grid().num_voxels, cfg.decoder_channels_per_frame
    head = 2 * cfg.num_output_frames * voxels * (c * c + c * cfg.num_classes)
    assert round(report["parts"]["occupancy_head"]["gflops_torch"] * 1e9) == head
    parts = sum(part["gflops_torch"] for part in report["parts"].values())
    assert abs(parts - report["gflops_torch"]) < 1e-9 * report["gflops_torch"]
    assert 0 < report["parts"]["top_level"]["gflops_torch"] < 1e-3 * report["gflops_torch"]
    assert report["gmacs"] * 2 == report["gflops_torch"]
    # the lifting's element-wise work is counted analytically: points x context channels
    points = 3 * 6 * cfg.num_depth_bins * cfg.feature_size[0] * cfg.feature_size[1]
    assert round(report["uncounted_gflops_analytic"]["voxel_pool_scatter_add"] * 1e9) == points * cfg.context_channels


def test_synthetic_batch_fits_the_contract():
    cfg = load_model_config("tiny")
    batch = synthetic_batch(cfg, batch_size=1)
    assert batch["labels"].shape == (1, 5, 64, 64, 5) and batch["flow_mask"].dtype == torch.bool
    assert 0 < (batch["depth"] > 0).float().mean() < 0.2
    assert torch.all(batch["relative_pose"][:, 0] == 0)


def test_profile_command_reports_bad_input_in_one_line(capsys):
    assert main(["profile", "--config", "no_such_preset"]) == 2
    assert "no_such_preset" in capsys.readouterr().err
    assert main(["profile", "--config", "tiny", "--no-train-step", "model.image_encoder=nope"]) == 2
    assert "choices" in capsys.readouterr().err
