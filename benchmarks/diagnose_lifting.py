"""Where does the tiny OCFNet lose the objects: in the images, the depth, the lifting or the 3D part?

Trains the tiny OCFNet-dagger (task 1) on ``bench_forecast.py``'s world (same flags, ``--reuse-world``)
for ``--steps`` with one diagnostic substitution (``--probe``), forecasts the val split (scenes it
never trained on) and prints the protocol's task-1 figures (IoU_c, IoU_f, held IoU_f, motion gain)
and, for the final model, what its image side sees on the val split: the semantic head's GMO IoU
over feature cells (``model.semantic`` aux / lift), the depth error at the cells with a LiDAR
point, and the model-grid GMO IoU at t = 0.

``--probe``:
- ``none``: the model as configured;
- ``lidar-depth``: every t = 0 image's depth distribution replaced, at each feature cell that holds a
  LiDAR point, by a certain one at that point's bin (training and forecasting): the model with
  perfect depth where the LiDAR sees;
- ``labels-input``: the present volume replaced by the one-hot t = 0 model-grid labels (GMO x 10,
  free x 1) and the past volumes by zeros: what the 3D part reaches when the lifting is perfect;
- ``lidar-input``: the present volume replaced by the t = 0 LiDAR points seen by the cameras (every
  pixel of the depth map, placed ``SEMANTIC_PUSH`` behind the surface), counted per voxel as GMO
  (x 10) or not by their voxel's label, the past volumes by zeros: what the 3D part makes of
  perfect depth and classes of the visible surfaces, at the LiDAR's density;
- ``lidar-cells``: the same with one point per ray of the lifting (the nearest of each
  ``model.lift_stride`` pixel cell): perfect depth and classes at the density the cameras lift;
- ``lidar-cells-semantic``: the same, each point counted GMO by the probability the model's own
  semantic head (``model.semantic``) gives its feature cell: perfect depth, the model's classes.

The probes patch ``OCFNet`` / ``LiftSplat`` for the run (they read the batch's LiDAR depth and
labels, which a real forecaster never sees), so this is a diagnostic, never a method. A run of
500 steps takes 10-12 min at one thread on 2 cores (docs/training.md, "What keeps the tiny OCFNet
from localising objects"); ``[key=value ...]`` overrides go to the training config::

    python benchmarks/diagnose_lifting.py --out bench-forecast --reuse-world --probe lidar-depth model.semantic=lift
"""

from __future__ import annotations

import contextlib
import shutil
import sys
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_forecast import StepProgress, cpu_seconds, make_world, score  # noqa: E402
from common import make_parser, report  # noqa: E402

PROBES = ("none", "lidar-depth", "labels-input", "lidar-input", "lidar-cells", "lidar-cells-semantic")


@contextlib.contextmanager
def probe(name: str):
    """Patch OCFNet for the diagnostic ``name`` (a key of ``PROBES``) while the context lasts."""
    from cam4docc import geometry
    from cam4docc.models import lifting, ocfnet
    from cam4docc.models.losses import SEMANTIC_PUSH, depth_bin_index, downsample_depth, label_points

    saved = ocfnet.OCFNet.forward, ocfnet.OCFNet.lift_frames, lifting.LiftSplat.forward
    forward, lift_frames, lift_forward = saved

    def forward_showing_the_lifting_the_batch(self, batch):
        self.lifting.probe_batch, self.lifting.probe_bins = batch, self.cfg.depth_bins
        return forward(self, batch)

    def lift_with_lidar_depth(self, features, intrinsics, lidar_from_camera, num_volumes):
        depth_net, depth = self.depth_net, self.probe_batch["depth"].float()

        def certain_where_lidar(features, cameras):  # the t = 0 images are each volume's last N
            logits, context = type(depth_net).forward(depth_net, features, cameras)
            batch_size, cameras_per_frame = depth.shape[:2]
            nearest = downsample_depth(depth, depth.shape[-1] // logits.shape[-1])
            index, valid = depth_bin_index(nearest, self.probe_bins, logits.shape[1])
            one_hot = F.one_hot(index, logits.shape[1])
            per_frame = logits.view(batch_size, -1, cameras_per_frame, *logits.shape[1:]).clone()
            per_frame[:, -1] = torch.where(valid[:, :, None], one_hot.movedim(-1, 2) * 40.0 - 20.0, per_frame[:, -1])
            return per_frame.view_as(logits), context

        depth_net.forward = certain_where_lidar
        try:
            return lift_forward(self, features, intrinsics, lidar_from_camera, num_volumes)
        finally:
            del depth_net.forward

    def labels_input(self, batch):
        volumes, outputs = lift_frames(self, batch)
        labels = batch["labels"][:, 0]
        present = torch.zeros_like(volumes[:, -1])
        present[:, 0], present[:, 1] = (labels == 1).float() * 10, (labels == 0).float()
        return torch.cat([torch.zeros_like(volumes[:, :-1]), present[:, None]], dim=1), outputs

    def lidar_input(self, batch):
        volumes, outputs = lift_frames(self, batch)
        # every pixel's point, or (lidar-cells) the nearest one of each cell the lifting casts a ray from
        stride = 1 if name == "lidar-input" else self.cfg.lift_stride or self.cfg.feature_stride
        depth = downsample_depth(batch["depth"].float(), stride).flatten(2)  # B x N x P, inf = no point
        has_point = torch.isfinite(depth)
        height, width = batch["depth"].shape[-2:]
        pixels = lifting.cell_centres(height // stride, width // stride, stride, depth.device)
        camera_points = geometry.torch_unproject(
            pixels, torch.where(has_point, depth + SEMANTIC_PUSH, torch.zeros_like(depth)),
            batch["intrinsics"][:, -1].float())
        points = geometry.torch_transform_points(batch["lidar_from_camera"][:, -1].float(), camera_points)
        if name == "lidar-cells-semantic":  # each point's class as the model's own semantic head sees its cell
            if "semantic_logits" not in outputs or outputs["semantic_logits"].shape[-2:] != (height // stride,
                                                                                            width // stride):
                raise ValueError("--probe lidar-cells-semantic needs model.semantic (aux or lift) and "
                                 "model.feature_stride equal to model.lift_stride")
            gmo = outputs["semantic_logits"].float().softmax(dim=2)[:, :, 1].flatten(1) * has_point.flatten(1)
            seen = torch.stack([gmo * 10, has_point.flatten(1).float() - gmo], dim=-1)
        else:
            labels = label_points(points.flatten(1, 2)[:, None], has_point.flatten(1)[:, None],
                                  batch["labels"][:, :1], self.grid, 255)[:, 0]  # B x NP
            seen = torch.stack([(labels == 1).float() * 10, ((labels != 1) & (labels != 255)).float()], dim=-1)
        present = torch.zeros_like(volumes[:, -1])
        present[:, :2] = lifting.voxel_pool(seen, points.flatten(1, 2), self.grid, len(seen),
                                            torch.arange(len(seen), device=seen.device)).clamp_max(10.0)
        return torch.cat([torch.zeros_like(volumes[:, :-1]), present[:, None]], dim=1), outputs

    try:
        if name == "lidar-depth":
            ocfnet.OCFNet.forward = forward_showing_the_lifting_the_batch
            lifting.LiftSplat.forward = lift_with_lidar_depth
        elif name == "labels-input":
            ocfnet.OCFNet.lift_frames = labels_input
        elif name in ("lidar-input", "lidar-cells", "lidar-cells-semantic"):
            ocfnet.OCFNet.lift_frames = lidar_input
        yield
    finally:
        ocfnet.OCFNet.forward, ocfnet.OCFNet.lift_frames, lifting.LiftSplat.forward = saved


def image_side(checkpoint: str, built: Path, max_items: int = 8) -> dict[str, float]:
    """The final model's image side on the val split (feature cells, t = 0): semantic-head GMO
    IoU (when it has one), median |depth mode - LiDAR| in metres and the share within 2 m, and
    the model-grid GMO IoU at t = 0."""
    from cam4docc.data import collate
    from cam4docc.data.dataset import OccupancyDataset
    from cam4docc.engine.module import load_checkpoint
    from cam4docc.models import build_model
    from cam4docc.models.losses import downsample_depth, semantic_targets

    config, state, _ = load_checkpoint(checkpoint)
    model = build_model(config.model).eval()
    model.load_state_dict(state)
    dataset = OccupancyDataset(built, "val", 1, config.input_spec(), config.data)
    low, high, step = config.model.depth_bins
    counts = torch.zeros(5)  # semantic tp, fp, fn; grid intersection, union
    errors = []
    for item in range(0, len(dataset), max(1, len(dataset) // max_items)):
        batch = collate([dataset[item]])
        with torch.no_grad():
            outputs = model(batch)
        stride = batch["depth"].shape[-1] // outputs["depth_logits"].shape[-1]
        nearest = downsample_depth(batch["depth"], stride)
        centres = low + (torch.arange(outputs["depth_logits"].shape[2]) + 0.5) * step
        mode = centres[outputs["depth_logits"].argmax(2)]
        errors.append((mode - nearest).abs()[torch.isfinite(nearest) & (nearest < high)])
        if "semantic_logits" in outputs:
            target = semantic_targets(batch["depth"], batch["intrinsics"][:, -1], batch["lidar_from_camera"][:, -1],
                                      batch["labels"][:, 0], config.model.voxel_grid(), stride, 255)
            gmo, valid = outputs["semantic_logits"].argmax(2) == 1, target != 255
            counts[:3] += torch.stack([(gmo & (target == 1)).sum(), (gmo & valid & (target != 1)).sum(),
                                       (~gmo & (target == 1)).sum()])
        predicted, labels = outputs["occupancy_logits"][0, 0].argmax(0) == 1, batch["labels"][0, 0]
        union = (predicted | (labels == 1)) & (labels != 255)
        counts[3:] += torch.stack([(predicted & (labels == 1)).sum(), union.sum()])
    error = torch.cat(errors)
    figures = {"depth_median_error_m": round(float(error.median()), 2),
               "depth_within_2m": round(float((error < 2).float().mean()), 3),
               "model_grid_gmo_iou_t0": round(float(counts[3] / counts[4].clamp_min(1)), 3)}
    if counts[:3].sum() > 0:
        figures["semantic_gmo_cell_iou"] = round(float(counts[0] / counts[:3].sum()), 3)
    return figures


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--out", default="bench-forecast", help="working folder (world, run, forecasts)")
    parser.add_argument("--seed", type=int, default=2026)
    parser.add_argument("--scenes", type=int, default=40)
    parser.add_argument("--frames", type=int, default=10)
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--reuse-world", action="store_true")
    parser.add_argument("--image-size", type=int, nargs=2, default=(90, 160), metavar=("H", "W"),
                        help="the world's camera images (the labels of a seed do not depend on them)")
    parser.add_argument("--probe", choices=PROBES, default="none")
    parser.add_argument("--name", help="the run's folder under OUT/diagnose (default: the probe's name)")
    parser.add_argument("overrides", nargs="*", metavar="key=value", help="training config overrides")
    args = parser.parse_args()

    from cam4docc.engine.config import load_experiment
    from cam4docc.engine.predict import predict
    from cam4docc.engine.train import train

    out = Path(args.out)
    built, world = make_world(out, args.seed, args.scenes, args.frames, args.workers, reuse=args.reuse_world,
                              image_size=tuple(args.image_size))
    run_dir = out / "diagnose" / (args.name or args.probe)
    config = load_experiment("tiny", ["task=1", f"trainer.max_steps={args.steps}", "trainer.max_epochs=100000",
                                      "trainer.limit_val_batches=0", "trainer.progress_bar=false",
                                      f"data.workers={args.workers}", "data.cache=true", *args.overrides])
    started = cpu_seconds()
    with probe(args.probe):
        result = train(config, built, run_dir / "run", callbacks=[StepProgress(f"probe {args.probe}", args.steps)])
        shutil.rmtree(run_dir / "forecast", ignore_errors=True)
        predict(result["checkpoint"], str(built), str(run_dir / "forecast"), split="val", workers=0, with_flow=False)
        figures = {"probe": args.probe, "overrides": args.overrides, "steps": result["global_step"],
                   **score(built, run_dir / "forecast"), **image_side(result["checkpoint"], built)}
    figures["cpu_minutes"] = round((cpu_seconds() - started) / 60, 1)
    report("diagnose_IoU_c", round(figures["IoU_c"], 2), "%", figures, args.json)


if __name__ == "__main__":
    main()
