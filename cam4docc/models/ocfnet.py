"""OCFNet, assembled by name from a ``ModelConfig``: image encoder -> LSS lifting -> warp of the
past volumes into the present frame -> pose channels -> per stream (occupancy, flow): 3D ResNet-18
voxel encoder -> residual prediction module -> 3D FPN decoder -> head."""

from __future__ import annotations

import torch
from torch import nn

from cam4docc.models import (  # noqa: F401  (register their parts)
    prediction,
    reference_image,
    reference_voxel,
    voxel_encoder,
    voxel_sampling,
)
from cam4docc.models.config import ModelConfig
from cam4docc.models.decoder import FrameHead
from cam4docc.models.image_encoder import build_image_encoder
from cam4docc.models.lifting import full_dtype, full_precision
from cam4docc.models.reference_voxel import reference_poses, reference_warp
from cam4docc.models.registry import DECODERS, HEADS, LIFTINGS, MODELS, PREDICTORS, VOXEL_ENCODERS
from cam4docc.models.warp import grid_sample_flops, warp_to_present

POSE_CHANNELS = 6
COORDINATE_CHANNELS = 3


def coordinate_volume(shape: tuple[int, int, int], device=None) -> torch.Tensor:
    """``3 x X' x Y' x Z'``: each voxel centre's (x, y, z) index scaled to [-1, 1] over the grid
    (the grid is centred on the present LIDAR_TOP in x and y)."""
    axes = [(torch.arange(n, device=device, dtype=torch.float32) + 0.5) / n * 2 - 1 for n in shape]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"))


def expected_input_shapes(cfg: ModelConfig, batch_size: int) -> dict[str, tuple[int, ...]]:
    """The model's input tensors and their shapes (the data contract; see ``cam4docc.models``)."""
    t_in, n = cfg.num_input_frames, len(cfg.cameras)
    height, width = cfg.image_size
    return {
        "images": (batch_size, t_in, n, 3, height, width),
        "intrinsics": (batch_size, t_in, n, 3, 3),
        "lidar_from_camera": (batch_size, t_in, n, 4, 4),
        "present_from_lidar": (batch_size, t_in, 4, 4),
        "relative_pose": (batch_size, t_in, POSE_CHANNELS),
    }


def check_batch(cfg: ModelConfig, batch: dict) -> int:
    """Raise ValueError naming the first missing or misshapen input; return the batch size."""
    if "images" not in batch:
        raise ValueError("model input: batch has no 'images'")
    batch_size = batch["images"].shape[0]
    for key, shape in expected_input_shapes(cfg, batch_size).items():
        if key not in batch:
            raise ValueError(f"model input: batch has no {key!r} (expected {shape})")
        if tuple(batch[key].shape) != shape:
            raise ValueError(
                f"model input {key!r}: shape {tuple(batch[key].shape)}, expected {shape} from the model config"
            )
    return batch_size


class PredictionStream(nn.Module):
    """``F_pm`` ``B x T_in (c + 6) x X' x Y' x Z'`` -> decoded ``B x (Nf + 1) c_dec x X' x Y' x Z'``:
    voxel encoder -> prediction module -> voxel decoder."""

    def __init__(self, cfg: ModelConfig, in_channels: int):
        super().__init__()
        self.encoder = VOXEL_ENCODERS.get(cfg.voxel_encoder)(cfg, in_channels)
        self.predictor = PREDICTORS.get(cfg.predictor)(cfg)
        self.decoder = DECODERS.get(cfg.decoder)(cfg, self.predictor.out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decoder(self.predictor(self.encoder(x)))


class MultiFrameLifting:
    """The multi-frame feature aggregation shared by OCFNet and its baselines: call
    ``init_lifting(cfg)`` in ``__init__`` (after ``nn.Module.__init__``)."""

    def init_lifting(self, cfg: ModelConfig) -> None:
        """The config, the model's voxel grid, the image encoder and the lifting (``cfg.lifting``)."""
        self.cfg = cfg
        self.grid = cfg.voxel_grid()
        self.image_encoder = build_image_encoder(cfg)
        self.lifting = LIFTINGS.get(cfg.lifting)(cfg, self.image_encoder.out_channels)

    def lift_frames(self, batch: dict) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Per-frame voxel features in the present frame ``B x T_in x c x X' x Y' x Z'`` (image
        encoder -> LSS lifting -> past volumes warped by the ego poses) and the t = 0 image
        outputs: ``depth_logits`` ``B x N x D x h x w`` (and ``semantic_logits``
        ``B x N x C x h x w`` with ``cfg.semantic`` on)."""
        cfg = self.cfg
        batch_size = check_batch(cfg, batch)
        images = batch["images"]
        t_in, n = images.shape[1], images.shape[2]
        features = self.image_encoder(images.flatten(0, 2))
        volumes, image_outputs = self.lifting(
            features, batch["intrinsics"].flatten(0, 2), batch["lidar_from_camera"].flatten(0, 2), batch_size * t_in
        )
        volumes = volumes.view(batch_size, t_in, *volumes.shape[1:])
        with full_precision(images.device):
            if cfg.warp == "nearest" and cfg.warp_past and t_in > 1:
                volumes = reference_warp(volumes.to(full_dtype(volumes)), batch["present_from_lidar"].float(),
                                         self.grid, cfg.warp_last_chunk, cfg.warp_chunk_gradient)
            if cfg.warp == "resample" and cfg.warp_past and t_in > 1:
                past = warp_to_present(
                    volumes[:, :-1].flatten(0, 1), batch["present_from_lidar"][:, :-1].flatten(0, 1).float(), self.grid
                )
                volumes = torch.cat([past.view(batch_size, t_in - 1, *past.shape[1:]), volumes[:, -1:]], dim=1)
        present = {key: value.view(batch_size, t_in, n, *value.shape[1:])[:, -1]
                   for key, value in image_outputs.items()}
        return volumes, present

    def uncounted_flops(self, batch_size: int = 1) -> dict[str, int]:
        """Analytic FLOPs of the work torch's FLOP counter does not see (element-wise lifting,
        scatter-add voxel pooling, the grid_sample warp), for one forward of ``batch_size``."""
        cfg = self.cfg
        images = batch_size * cfg.num_input_frames * len(cfg.cameras)
        flops = self.lifting.analytic_flops(images)
        if cfg.warp_past and cfg.num_past > 0:
            shape = (batch_size * cfg.num_past, cfg.lifted_channels, *self.grid.shape)
            flops["warp_grid_sample"] = grid_sample_flops(shape)
        return flops


class OCFNet(MultiFrameLifting, nn.Module):
    """``forward(batch) -> outputs``; shapes in the ``cam4docc.models`` docstring."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.init_lifting(cfg)
        per_frame = cfg.lifted_channels + (POSE_CHANNELS if cfg.pose_channels else 0)
        in_channels = cfg.num_input_frames * per_frame + (COORDINATE_CHANNELS if cfg.coordinate_channels else 0)
        self.occupancy_stream = PredictionStream(cfg, in_channels)
        self.flow_stream = PredictionStream(cfg, in_channels) if cfg.separate_flow_stream else None
        self.occupancy_head = HEADS.get(cfg.head)(cfg, cfg.num_classes, "occupancy")
        self.flow_head = HEADS.get(cfg.head)(cfg, 3, "flow")
        if cfg.occupancy_prior is not None:
            prior = torch.tensor(cfg.occupancy_prior[: cfg.num_classes], dtype=torch.float32)
            with torch.no_grad():
                self.occupancy_head.out.bias.copy_((prior / prior.sum()).log())

    def forward(self, batch: dict) -> dict[str, torch.Tensor]:
        volumes, image_outputs = self.lift_frames(batch)
        if self.cfg.pose_channels:
            pose = (reference_poses(batch["present_from_lidar"].float(), self.grid)
                    if self.cfg.pose_encoding == "reference" else batch["relative_pose"])
            pose = pose.to(volumes.dtype)[..., None, None, None]
            volumes = torch.cat([volumes, pose.expand(-1, -1, -1, *volumes.shape[3:])], dim=2)
        motion_aware = volumes.flatten(1, 2)  # F_pm: B x T_in (c + 6) x X' x Y' x Z'
        if self.cfg.coordinate_channels:  # (+ 3 coordinate channels)
            coordinates = coordinate_volume(tuple(motion_aware.shape[2:]), motion_aware.device)
            motion_aware = torch.cat([motion_aware, coordinates.expand(len(motion_aware), -1, -1, -1, -1)], dim=1)
        occupancy = self.occupancy_stream(motion_aware)
        flow = self.flow_stream(motion_aware) if self.flow_stream is not None else occupancy
        occupancy, flow, past = self.occupancy_head(occupancy), self.flow_head(flow), self.cfg.num_past_outputs
        outputs = {"occupancy_logits": occupancy[:, past:], "flow": flow[:, past:], **image_outputs}
        if past:  # the reference's frames before the present (t = -past..-1)
            outputs.update(occupancy_logits_past=occupancy[:, :past], flow_past=flow[:, :past])
        return outputs


@HEADS.register("frame")
def _frame_head(cfg: ModelConfig, out_channels: int, role: str) -> nn.Module:
    return FrameHead(cfg.num_predicted_frames, cfg.decoder_channels_per_frame, out_channels, cfg.norm_3d)


@MODELS.register("ocfnet")
def _ocfnet(cfg: ModelConfig) -> nn.Module:
    return OCFNet(cfg)


def build_model(cfg: ModelConfig) -> nn.Module:
    """The model named by ``cfg.name`` (ValueError naming the choices if unknown), its residual
    blocks checkpointed with ``cfg.checkpointing``."""
    model = MODELS.get(cfg.name)(cfg)
    if cfg.checkpointing:
        from cam4docc.models.checkpointing import checkpoint_blocks

        checkpoint_blocks(model)
    return model
