"""PowerBEV (Li et al., IJCAI 2023; github EdwardLeeLPZ/PowerBEV), the network of the paper's
PowerBEV-3D baseline: ``name: powerbev`` (presets ``cam4docc/configs/baselines/powerbev*.yaml``).

Cameras -> EfficientNet image encoder (``powerbev_encoder``) -> depth x context lifted on
PowerBEV's frustum and summed into a BEV grid in the ego frame (long setting: 200 x 200 cells of
0.5 m over +-50 m, height collapsed into one 20 m cell) -> past BEV features warped into the
present frame by the ego motion, the 6-DoF ego motion appended per frame -> two spatio-temporal
branches and heads (``powerbev_stconv``) -> per frame t = -1..Nf BEV segmentation logits
(background, GMO) and the 2D backward centripetal flow (in cells; channel 0 along Y, the
columns, channel 1 along X, the rows, as PowerBEV's labels). Instances come from the
flow-warping post-processing (``powerbev_instances``); PowerBEV-3D lifts them to the 3D grid
(``powerbev_lifting``).

Frames: our batches are in the LiDAR frame; PowerBEV's BEV is in the ego frame. The LiDAR's pose in
the ego frame, each input frame's own (the batch's ``ego_from_lidar``, stored by the builder: Lyft's
differs per log; for a root built without it ``model.powerbev.lidar_in_ego``, nuScenes'
calibration), turns ``lidar_from_camera`` into ``ego_from_camera`` and ``present_from_lidar`` into
the ego motion PowerBEV reads (entry k: frame k seen from frame k + 1; FIERY's ``future_egomotion``).

Outputs (``forward(batch)``): ``bev_segmentation`` ``B x (Nf+2) x 2 x X x Y``, ``bev_flow``
``B x (Nf+2) x 2 x X x Y`` (t = -1..Nf), ``uncertainty`` (2: PowerBEV's learned loss weights,
held by the model as in its training module), ``ego_from_lidar`` ``B x 4 x 4`` (the present frame's
calibration, which the lifting reads), and for the engine's validation the contract's
``occupancy_logits`` / ``flow`` at model resolution (``powerbev_lifting.model_grid_forecast``).
``cam4docc predict`` writes ``sparse_forecast``: PowerBEV-3D, the reference's lifting, and
``bev_forecast``: PowerBEV's own BEV segmentation and instances (``io.bev``, ``PRED/bev/``).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from cam4docc import geometry, io
from cam4docc.models.baselines.powerbev_encoder import PowerBEVImageEncoder, bev_frustum, frustum_points, splat_to_bev
from cam4docc.models.baselines.powerbev_instances import predict_instances
from cam4docc.models.baselines.powerbev_lifting import lift_forecast, model_grid_forecast, model_grid_lookup
from cam4docc.models.baselines.powerbev_losses import PowerBEVLoss
from cam4docc.models.baselines.powerbev_stconv import BEVHead, SpatioTemporalBranch, warp_to_present_bev
from cam4docc.models.config import ModelConfig
from cam4docc.models.reference_voxel import pose_vector
from cam4docc.models.registry import LOSSES, MODELS

BEV_CLASSES = 2  # background, GMO (PowerBEV's SEMANTIC_SEG.WEIGHTS has two entries)
EGOMOTION_CHANNELS = 6
#: PowerBEV's initial head biases: background favoured (softmax GMO ~ 1 %), no flow.
SEGMENTATION_BIAS = (4.6, 0.0)


def bev_bounds(cfg: ModelConfig) -> torch.Tensor:
    """``3 x 3`` float32 (lower edge, upper edge, step) for x, y, z, the lower edge computed as
    PowerBEV does (first cell centre minus half a cell, in float32), so its cells are ours."""
    rows = [cfg.powerbev.x_bound, cfg.powerbev.y_bound, cfg.powerbev.z_bound]
    step = torch.tensor([r[2] for r in rows])
    lower = torch.tensor([r[0] + r[2] / 2.0 for r in rows]) - step / 2.0
    return torch.stack([lower, torch.tensor([r[1] for r in rows]), step], dim=1)


def bev_shape(cfg: ModelConfig) -> tuple[int, int]:
    """X x Y cells of the BEV grid."""
    p = cfg.powerbev
    return tuple(int(round((b[1] - b[0]) / b[2])) for b in (p.x_bound, p.y_bound))


def ego_from_lidar(cfg: ModelConfig) -> np.ndarray:
    """4 x 4: the LIDAR_TOP frame in the ego frame (``model.powerbev.lidar_in_ego``)."""
    x, y, z, yaw = cfg.powerbev.lidar_in_ego
    return geometry.make_transform(geometry.yaw_to_matrix(np.deg2rad(yaw)), (x, y, z))


def ego_egomotion(present_from_lidar: torch.Tensor, ego_from_lidar: torch.Tensor) -> torch.Tensor:
    """``B x T x 4 x 4`` (present LiDAR <- frame-t LiDAR) -> ``B x T x 6`` PowerBEV's ego motion:
    entry k the pose vector of ego frame k seen from ego frame k + 1; the last entry (the present's
    motion to the next frame, which PowerBEV never reads) is zero. ``ego_from_lidar``: the LiDAR
    calibration, ``4 x 4`` for all frames or ``B x T x 4 x 4`` per frame. Composed in float64."""
    poses = present_from_lidar.double()
    ego = ego_from_lidar.double().to(poses.device).expand(poses.shape)
    motion = ego[:, 1:] @ torch.linalg.inv(poses[:, 1:]) @ poses[:, :-1] @ torch.linalg.inv(ego[:, :-1])
    vectors = pose_vector(motion).float()
    return torch.cat([vectors, vectors.new_zeros(vectors.shape[0], 1, 6)], dim=1)


class PowerBEVNet(nn.Module):
    """PowerBEV's network (module docstring); ``forward_bev`` takes PowerBEV's own inputs."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        p = self.powerbev = cfg.powerbev
        self.cfg = cfg
        self.register_buffer("bounds", bev_bounds(cfg), persistent=False)
        frustum = bev_frustum(cfg.image_size, cfg.feature_stride, cfg.depth_bins)
        self.register_buffer("frustum", frustum, persistent=False)
        self.register_buffer("ego_from_lidar", torch.as_tensor(ego_from_lidar(cfg), dtype=torch.float32),
                             persistent=False)
        flat, inside = model_grid_lookup(cfg, ego_from_lidar(cfg))
        self.register_buffer("model_grid_cell", flat, persistent=False)
        self.register_buffer("model_grid_inside", inside, persistent=False)
        self._lookups: dict[bytes, tuple[torch.Tensor, torch.Tensor]] = {}  # one calibration's (model_grid_lookup)
        self.extent = (p.x_bound[1], p.y_bound[1])  # PowerBEV's spatial_extent: the upper bounds
        self.encoder = PowerBEVImageEncoder(p.trunk, cfg.context_channels, frustum.shape[0],
                                            cfg.pretrained_path, cfg.pretrained)
        frames_in, frames_out = cfg.num_input_frames, cfg.num_future + 2
        in_channels = cfg.context_channels + EGOMOTION_CHANNELS
        branch = (in_channels, p.features, p.blocks, frames_in, frames_out, p.latent)
        self.segmentation_branch = SpatioTemporalBranch(*branch)
        self.segmentation_head = BEVHead(p.latent, BEV_CLASSES)
        self.flow_branch = SpatioTemporalBranch(*branch)
        self.flow_head = BEVHead(p.latent, 2)
        with torch.no_grad():
            self.segmentation_head.out.bias.copy_(torch.tensor(SEGMENTATION_BIAS))
            self.flow_head.out.bias.zero_()
        # PowerBEV's uncertainty weights (its training module puts them on the model)
        self.segmentation_uncertainty = nn.Parameter(torch.tensor(0.0))
        self.flow_uncertainty = nn.Parameter(torch.tensor(0.0))
        for module in self.modules():
            if isinstance(module, (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d)):
                module.momentum = p.bn_momentum

    def bev_features(self, images: torch.Tensor, intrinsics: torch.Tensor,
                     ego_from_camera: torch.Tensor) -> torch.Tensor:
        """``B x T x N x 3 x H x W`` images, ``B x T x N x 3 x 3`` intrinsics (pixels), ``B x T x N x
        4 x 4`` ego_from_camera -> BEV features ``B x T x C x X x Y``, each frame in its own ego frame."""
        b, t, n = images.shape[:3]
        points = frustum_points(self.frustum, intrinsics.flatten(0, 1).float(), ego_from_camera.flatten(0, 1).float())
        lifted = self.encoder(images.flatten(0, 2))
        lifted = lifted.view(b * t, n, *lifted.shape[1:])
        bev = splat_to_bev(lifted, points, self.bounds, bev_shape(self.cfg))
        return bev.view(b, t, *bev.shape[1:])

    def forward_bev(self, images: torch.Tensor, intrinsics: torch.Tensor, ego_from_camera: torch.Tensor,
                    egomotion: torch.Tensor) -> dict[str, torch.Tensor]:
        """PowerBEV's ``forward`` on its inputs (frames t = -Np..0; ``egomotion`` ``B x T x 6`` as
        ``ego_egomotion``) -> ``bev_segmentation``, ``bev_flow`` ``B x (Nf+2) x 2 x X x Y``."""
        x = warp_to_present_bev(self.bev_features(images, intrinsics, ego_from_camera), egomotion, self.extent)
        b, t = x.shape[:2]
        # frame k gets the motion from frame k - 1 to k; the oldest frame gets zeros
        motion = torch.cat([torch.zeros_like(egomotion[:, :1]), egomotion[:, : t - 1]], dim=1)
        x = torch.cat([x, motion[..., None, None].expand(-1, -1, -1, *x.shape[-2:])], dim=2)
        return {"bev_segmentation": self.segmentation_head(self.segmentation_branch(x)),
                "bev_flow": self.flow_head(self.flow_branch(x))}

    def calibration(self, batch: dict) -> torch.Tensor:
        """``B x T_in x 4 x 4`` ego <- LIDAR_TOP of each input frame: the batch's ``ego_from_lidar``
        (stored by the builder per frame: Lyft's differs per log) or, for a root built before it
        was stored, ``model.powerbev.lidar_in_ego`` for every frame."""
        poses = batch["present_from_lidar"]
        if "ego_from_lidar" in batch:
            return batch["ego_from_lidar"].float().to(self.ego_from_lidar.device)
        return self.ego_from_lidar.expand(*poses.shape[:2], 4, 4)

    def forward(self, batch: dict) -> dict[str, torch.Tensor]:
        ego = self.calibration(batch)
        ego_from_camera = ego[:, :, None] @ batch["lidar_from_camera"].float()
        egomotion = ego_egomotion(batch["present_from_lidar"], ego).to(ego.device)
        outputs = self.forward_bev(batch["images"], batch["intrinsics"], ego_from_camera, egomotion)
        outputs["uncertainty"] = torch.stack([self.segmentation_uncertainty, self.flow_uncertainty])
        outputs["ego_from_lidar"] = ego[:, -1]  # the present frame's: the lifting's (sparse_forecast)
        logits, flow = [], []
        for b, present in enumerate(outputs["ego_from_lidar"]):
            cell, inside = self.model_grid_lookup(present)
            sample = model_grid_forecast(outputs["bev_segmentation"][b:b + 1], outputs["bev_flow"][b:b + 1], cell,
                                         inside, torch.linalg.inv(present), self.cfg)
            logits.append(sample[0])
            flow.append(sample[1])
        outputs["occupancy_logits"], outputs["flow"] = torch.cat(logits), torch.cat(flow)
        return outputs

    def model_grid_lookup(self, ego_from_lidar: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``model_grid_lookup`` of the calibration ``4 x 4``: the buffers for the configured one,
        else computed (and kept for the next sample of the same calibration: one per Lyft log)."""
        from torch._subclasses.fake_tensor import is_fake

        # no values to compute with (profile's meta count, memory's fake tensors): the buffers' shapes
        if ego_from_lidar.device.type == "meta" or is_fake(ego_from_lidar) or torch.equal(
                ego_from_lidar, self.ego_from_lidar):
            return self.model_grid_cell, self.model_grid_inside
        key = ego_from_lidar.detach().cpu().numpy().tobytes()
        if key not in self._lookups:
            flat, inside = model_grid_lookup(self.cfg, ego_from_lidar.detach().cpu().double().numpy())
            self._lookups = {key: (flat.to(ego_from_lidar.device), inside.to(ego_from_lidar.device))}
        return self._lookups[key]

    @torch.no_grad()
    def sparse_forecast(self, outputs: dict, b: int, grid: geometry.VoxelGrid,
                        with_flow: bool = True) -> io.SparseFrames:
        """PowerBEV-3D's forecast of sample ``b`` of ``outputs`` on the full ``grid`` (frames t =
        0..Nf): PowerBEV's instances (``powerbev_instances``) lifted as the reference lifts them
        (``powerbev_lifting``): GMO voxels with their instance ids and backward flow (metres), through
        the sample's present LiDAR calibration (``outputs["ego_from_lidar"]``, ``forward``'s; without
        it ``model.powerbev.lidar_in_ego``)."""
        flow = outputs["bev_flow"][b:b + 1].float()
        instances = self.bev_instances(outputs, b)
        present = outputs.get("ego_from_lidar")  # absent: outputs not of forward, the configured calibration
        ego = ego_from_lidar(self.cfg) if present is None else present[b].detach().cpu().double().numpy()
        lidar_from_ego = np.linalg.inv(ego)
        frames = []
        for frame in lift_forecast(instances, flow[0].cpu(), lidar_from_ego, grid, self.cfg):
            values = {"label": np.full(len(frame["flat"]), io.GMO, np.uint8)}
            if with_flow:
                values.update(instance=frame["instance"], flow=frame["flow"])
            frames.append((frame["flat"], values))
        return io.SparseFrames.from_frames(tuple(int(v) for v in grid.shape), frames)

    @torch.no_grad()
    def bev_instances(self, outputs: dict, b: int) -> torch.Tensor:
        """PowerBEV's instance ids ``S x X x Y`` (int64, CPU; frames t = -1..Nf, t = -1 all zero) of
        sample ``b`` of ``outputs`` (``powerbev_instances.predict_instances``), kept in
        ``outputs["bev_instances"]`` so that ``sparse_forecast`` and ``bev_forecast`` find them once."""
        kept = outputs.setdefault("bev_instances", {})
        if b not in kept:
            segmentation, flow = outputs["bev_segmentation"][b:b + 1].float(), outputs["bev_flow"][b:b + 1].float()
            centres_from_past = self.cfg.powerbev.centres_from_past
            kept[b] = predict_instances(segmentation, flow, self.extent[0], centres_from_past)[0].cpu()
        return kept[b]

    @torch.no_grad()
    def bev_forecast(self, outputs: dict, b: int) -> dict[str, np.ndarray]:
        """PowerBEV's own BEV output of sample ``b``, frames t = 0..Nf (what PowerBEV scores):
        ``segmentation`` uint8 ``(Nf+1) x X x Y`` (argmax: 0 background, 1 GMO) and ``instance``
        int32 ``(Nf+1) x X x Y`` (0 none), in the present ego frame, rows along x, and the grid's
        ``x_bound`` / ``y_bound`` (lower, upper, step metres) (``io.bev``, written by ``cam4docc predict``)."""
        segmentation = outputs["bev_segmentation"][b, 1:].float().argmax(1).to(torch.uint8).cpu().numpy()
        p = self.powerbev
        return {"segmentation": segmentation, "instance": self.bev_instances(outputs, b)[1:].numpy().astype(np.int32),
                "x_bound": tuple(p.x_bound), "y_bound": tuple(p.y_bound)}


@MODELS.register("powerbev")
def _powerbev(cfg: ModelConfig) -> nn.Module:
    return PowerBEVNet(cfg)


@LOSSES.register("powerbev")
def _powerbev_loss(cfg: ModelConfig) -> nn.Module:
    return PowerBEVLoss(cfg)
