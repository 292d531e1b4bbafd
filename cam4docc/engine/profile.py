"""``cam4docc profile``: parameters and FLOPs of a model preset, counted (not guessed) with torch's
FLOP counter on the meta device (no real memory), beside the paper's 370 M parameters and 6434
GFLOPs; for small presets also the time and peak memory of one real training step.

Units: torch's FlopCounterMode counts 2 FLOPs per multiply-accumulate; the paper's "GFLOPs" most
likely count multiply-accumulates (the mmcv convention), so both are reported, labelled. The
counter sees convolutions and matrix products only; the element-wise lifting (depth x context
outer product), the scatter-add voxel pooling and the grid_sample warp are counted analytically
and reported beside (they are well under 0.1 % of the total)."""

from __future__ import annotations

import argparse
import dataclasses
import os
import resource
import time
from typing import Any

PAPER_PARAMETERS = 370e6
PAPER_GFLOPS = 6434.0  # as printed in the paper; most likely multiply-accumulates (mmcv)
#: Presets cheaper than this (torch GFLOPs per forward) get a real training step by default.
AUTO_STEP_GFLOPS = 50.0


EXAMPLE = "cam4docc profile --config efficient --no-train-step --json efficient.json"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from cam4docc.arguments import add_overrides

    parser.add_argument("--config", required=True,
                        help="experiment preset (paper | tiny | efficient | ...) or a YAML; its model: is counted")
    parser.add_argument("--json", metavar="FILE", help="also write the result (and the resolved config) as JSON")
    parser.add_argument("--batch-size", type=int, default=1, help="samples per forward (default 1, as the paper)")
    step = parser.add_mutually_exclusive_group()
    step.add_argument("--train-step", dest="train_step", action="store_true", default=None,
                      help="time one real training step (default: only for presets under 50 GFLOPs)")
    step.add_argument("--no-train-step", dest="train_step", action="store_false")
    parser.add_argument("--device", default="cpu", help="device of the training step (cpu, cuda, cuda:1, ...)")
    parser.add_argument("--threads", type=int, help="torch CPU threads for the training step (default: torch's)")
    parser.add_argument("--steps", type=int, default=1, help="timed training steps after one warm-up (default 1)")
    parser.add_argument("--memory", action="store_true",
                        help="estimate the peak training memory per GPU (fp32 and bf16-mixed, traced on fake tensors: "
                             "about a minute each at the paper's size; model.checkpointing=true to compare)")
    add_overrides(parser, ("model",), "model.voxel_channels_per_frame=[4,8,16,32]")


def synthetic_batch(cfg, batch_size: int, device: Any = "cpu", seed: int = 0) -> dict:
    """Random inputs and targets of the model's contract shapes: six cameras around the car at
    1.5 m height looking outwards, small ego motion, a nuScenes-like LiDAR calibration
    (``ego_from_lidar``: LIDAR_TOP 0.94 m ahead of and 1.84 m above the ego origin, yawed -90 deg),
    random labels / flow / LiDAR depth."""
    import numpy as np
    import torch

    from cam4docc import geometry as geo
    from cam4docc.models import expected_input_shapes

    generator = torch.Generator().manual_seed(seed)
    shapes = expected_input_shapes(cfg, batch_size)
    height, width = cfg.image_size
    n = len(cfg.cameras)
    intrinsic = torch.tensor([[width / 2, 0.0, width / 2], [0.0, width / 2, height / 2], [0.0, 0.0, 1.0]])
    # x forward <- z, y left <- -x, z up <- -y
    camera_axes = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    cameras = [
        geo.make_transform(geo.yaw_to_matrix(2 * np.pi * i / n) @ camera_axes, [0.0, 0.0, 1.5]) for i in range(n)
    ]
    ego = [geo.make_transform(geo.yaw_to_matrix(0.02 * t), [2.0 * t, 0.0, 0.0]) for t in range(-cfg.num_past, 1)]
    relative = [np.zeros(6)] + [geo.transform_to_pose_vector(geo.invert_transform(a) @ b) for a, b in zip(ego, ego[1:])]
    grid = cfg.voxel_grid().shape
    frames = cfg.num_output_frames
    labels = torch.randint(0, cfg.num_classes, (batch_size, frames, *grid), generator=generator)
    batch = {
        "images": torch.randn(shapes["images"], generator=generator),
        "intrinsics": intrinsic.expand(shapes["intrinsics"]).clone(),
        "lidar_from_camera": torch.tensor(np.stack(cameras), dtype=torch.float32)
        .expand(shapes["lidar_from_camera"])
        .clone(),
        "present_from_lidar": torch.tensor(np.stack(ego), dtype=torch.float32)
        .expand(shapes["present_from_lidar"])
        .clone(),
        "relative_pose": torch.tensor(np.stack(relative), dtype=torch.float32).expand(shapes["relative_pose"]).clone(),
        "ego_from_lidar": torch.tensor(geo.make_transform(geo.yaw_to_matrix(-np.pi / 2), [0.94, 0.0, 1.84]),
                                       dtype=torch.float32).expand(shapes["present_from_lidar"]).clone(),
        "depth": torch.rand(batch_size, n, height, width, generator=generator) * 60,  # metres
        "labels": labels,
        "flow": torch.randn(batch_size, frames, 3, *grid, generator=generator),
        "flow_mask": labels == 1,
    }
    batch["depth"] *= torch.rand(batch["depth"].shape, generator=generator) < 0.05  # sparse, as LiDAR
    return {k: v.to(device) for k, v in batch.items()}


def count_model(cfg, batch_size: int = 1) -> dict[str, Any]:
    """Parameters and FLOPs of one forward of ``cfg``'s model, on the meta device."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from cam4docc.models import build_model, expected_input_shapes

    cfg = dataclasses.replace(cfg, pretrained_path=None, pretrained=None)  # counting needs no weights
    with torch.device("meta"):
        model = build_model(cfg)
        batch = {k: torch.empty(s) for k, s in expected_input_shapes(cfg, batch_size).items()}
    counter = FlopCounterMode(display=False)
    with counter, torch.no_grad():
        model(batch)
    per_module = counter.get_flop_counts()
    total = counter.get_total_flops()
    prefix = type(model).__name__
    part_flops = {name: sum(per_module.get(f"{prefix}.{name}", {}).values()) for name, _ in model.named_children()}
    parts = {
        name: {"parameters": sum(p.numel() for p in child.parameters()), "gflops_torch": part_flops[name] / 1e9}
        for name, child in model.named_children()
    }
    # work of the top-level module itself (the warp's pose and voxel-centre transforms)
    parts["top_level"] = {"parameters": 0, "gflops_torch": (total - sum(part_flops.values())) / 1e9}
    uncounted = model.uncounted_flops(batch_size) if hasattr(model, "uncounted_flops") else {}
    return {
        "parameters": sum(p.numel() for p in model.parameters()),
        "trainable_parameters": sum(p.numel() for p in model.parameters() if p.requires_grad),
        "gflops_torch": total / 1e9,
        "gmacs": total / 2e9,
        "parts": parts,
        "uncounted_gflops_analytic": {k: v / 1e9 for k, v in uncounted.items()},
    }


def _rss_mib() -> float:
    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def training_objects(cfg, batch_size: int, device: Any = None):
    """Model (train mode), loss, AdamW and a ``synthetic_batch`` of the contract's shapes, moved to
    ``device`` (None: where they are made, under the current tensor mode: ``engine.memory`` makes
    them as fake tensors, which cannot be moved); no ImageNet start is fetched."""
    import torch

    from cam4docc.models import build_loss, build_model

    cfg = dataclasses.replace(cfg, pretrained_path=None, pretrained=None)
    torch.manual_seed(0)
    model, loss_fn = build_model(cfg).train(), build_loss(cfg)
    if device is not None:
        model, loss_fn = model.to(device), loss_fn.to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-4, weight_decay=0.01)
    return model, loss_fn, optimizer, synthetic_batch(cfg, batch_size, device or "cpu")


def training_step(model, loss_fn, optimizer, batch: dict, precision: str = "32"):
    """One step in Lightning's order: forward (under bf16 autocast for ``bf16-mixed``), zero_grad,
    backward, optimiser step; returns the detached total loss (a 0-d tensor)."""
    from contextlib import nullcontext

    import torch

    autocast = (torch.autocast(batch["images"].device.type, dtype=torch.bfloat16) if precision == "bf16-mixed"
                else nullcontext())
    with autocast:
        total = loss_fn(model(batch), batch)["total"]
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    optimizer.step()
    return total.detach()


def measure_train_step(
    cfg, batch_size: int = 1, device: str = "cpu", threads: int | None = None, steps: int = 1
) -> dict[str, Any]:
    """Wall and CPU time and peak memory of real training steps (forward, Eq. 4 loss, backward,
    AdamW) on random inputs, after one warm-up step. CPU memory is the process's peak resident
    set (``ru_maxrss``); on CUDA it is ``torch.cuda.max_memory_allocated``."""
    import torch

    if threads:
        torch.set_num_threads(threads)
    device = torch.device(device)
    model, loss_fn, optimizer, batch = training_objects(cfg, batch_size, device)

    def step() -> float:
        return float(training_step(model, loss_fn, optimizer, batch))

    rss_before = _rss_mib()
    step()  # warm-up: allocator, lazy inits, optimizer state
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
    wall, cpu = time.perf_counter(), time.process_time()
    for _ in range(steps):
        loss = step()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    wall, cpu = (time.perf_counter() - wall) / steps, (time.process_time() - cpu) / steps
    result = {
        "device": str(device),
        "threads": torch.get_num_threads(),
        "batch_size": batch_size,
        "seconds_wall": wall,
        "seconds_cpu": cpu,
        "loss": loss,
        "rss_before_mib": rss_before,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    if device.type == "cuda":
        result["peak_gpu_allocated_mib"] = torch.cuda.max_memory_allocated(device) / 2**20
    return result


def profile(cfg, batch_size: int = 1, train_step: bool | None = None, **step_options) -> dict[str, Any]:
    """The full report: counts, ratios to the paper (and to the paper preset), the training step."""
    from cam4docc.models import load_model_config

    report: dict[str, Any] = {"batch_size": batch_size}
    counts = count_model(cfg, batch_size)
    if train_step is None:
        train_step = counts["gflops_torch"] < AUTO_STEP_GFLOPS
    if train_step:  # measured before anything else grows the process's peak memory
        report["train_step"] = measure_train_step(cfg, batch_size, **step_options)
    report.update(counts)
    report["paper"] = {
        "parameters": PAPER_PARAMETERS,
        "gflops": PAPER_GFLOPS,
        "gflops_unit": "most likely multiply-accumulates (mmcv)",
    }
    report["parameters_vs_paper"] = counts["parameters"] / PAPER_PARAMETERS
    report["gmacs_vs_paper_gflops"] = counts["gmacs"] / (PAPER_GFLOPS * batch_size)
    paper_cfg = load_model_config("paper")
    unweighted = {"pretrained_path": None, "pretrained": None}
    same = dataclasses.replace(cfg, **unweighted) == dataclasses.replace(paper_cfg, **unweighted)
    paper_preset = counts if same else count_model(paper_cfg, batch_size)
    report["gflops_vs_paper_preset"] = counts["gflops_torch"] / paper_preset["gflops_torch"]
    return report


def format_report(name: str, report: dict[str, Any]) -> str:
    lines = [f"model {name}: batch {report['batch_size']}"]
    lines.append(f"parameters                      {report['parameters'] / 1e6:10.2f} M      "
                 f"(paper 370 M: x{report['parameters_vs_paper']:.3g})")
    trainable = report.get("trainable_parameters", report["parameters"])
    if trainable != report["parameters"]:  # e.g. a frozen stem (the reference presets)
        lines.append(f"  trainable                     {trainable / 1e6:10.2f} M      ({trainable:,}; "
                     f"paper x{trainable / PAPER_PARAMETERS:.3g})")
    lines.append(f"FLOPs, torch counter (2 / MAC)  {report['gflops_torch']:10.2f} GFLOPs")
    lines.append(f"multiply-accumulates            {report['gmacs']:10.2f} GMACs  "
                 f"(paper 6434 \"GFLOPs\", most likely MACs: x{report['gmacs_vs_paper_gflops']:.3g})")
    lines.append(f"vs the paper preset's FLOPs     {100 * report['gflops_vs_paper_preset']:10.3g} %")
    for part, values in report["parts"].items():
        lines.append(f"  {part:28s}  {values['parameters'] / 1e6:9.2f} M  {values['gflops_torch']:10.2f} GFLOPs")
    uncounted = ", ".join(f"{k} {v:.3g}" for k, v in report["uncounted_gflops_analytic"].items())
    lines.append(f"not seen by the counter (analytic GFLOPs, not in the totals): {uncounted or 'none'}")
    for precision, memory in report.get("training_memory", {}).items():
        from cam4docc.engine.memory import GPU_SIZES_GIB, GiB, fits

        sizes = ", ".join(f"{size} GB {'yes' if fits(memory['peak'], size) else 'no'}" for size in GPU_SIZES_GIB)
        lines.append(f"training memory per GPU, {precision:10s} {memory['peak'] / GiB:7.1f} GiB estimated peak "
                     f"(activations {memory['peak_parts'].get('Activation', 0) / GiB:.1f}); fits {sizes}")
    step = report.get("train_step")
    if step:
        memory = f"peak RSS {step['peak_rss_mib']:.0f} MiB (RSS before the step {step['rss_before_mib']:.0f} MiB)"
        if "peak_gpu_allocated_mib" in step:
            memory = f"peak GPU memory {step['peak_gpu_allocated_mib']:.0f} MiB"
        lines.append(f"training step ({step['device']}, {step['threads']} threads): {step['seconds_wall']:.3f} s wall, "
                     f"{step['seconds_cpu']:.3f} s CPU, {memory}")
    lines.append(f"{name}_gflops_torch: {report['gflops_torch']:.2f} GFLOPs")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from cam4docc.config import load_section, resolve_config_path, to_dict
    from cam4docc.errors import UserError
    from cam4docc.io.atomic import atomic_write_json
    from cam4docc.models import ModelConfig

    if args.batch_size < 1 or args.steps < 1:
        raise UserError("--batch-size and --steps must be >= 1")
    if args.json:
        from cam4docc.io.paths import check_writable

        check_writable(args.json, "--json")  # before the (long) counting, not after it
    path = resolve_config_path(args.config)
    cfg = load_section(ModelConfig, path, "model", args.overrides)
    options = {"device": args.device, "threads": args.threads, "steps": args.steps}
    try:
        report = profile(cfg, args.batch_size, args.train_step, **options)
        if args.memory:
            from cam4docc.engine.memory import PRECISIONS, estimate_training_memory

            report["training_memory"] = {precision: estimate_training_memory(cfg, args.batch_size, precision)
                                         for precision in PRECISIONS}
    except (RuntimeError, ValueError) as error:  # e.g. an unknown part name, or no such device
        raise UserError(str(error)) from error
    name = path.stem
    report = {"config_name": name, **report, "config": to_dict(cfg)}
    if args.json:
        atomic_write_json(args.json, report)
    print(format_report(name, report))
    return 0
