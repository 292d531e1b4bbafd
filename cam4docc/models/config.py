"""``ModelConfig`` and ``LossConfig``: the typed settings of OCFNet, including the input spec the
data loader follows. Presets live in ``cam4docc/configs/models/{paper,tiny,efficient}.yaml`` under the
top-level key ``model:``; load one with ``load_model_config("paper", overrides)``."""

from __future__ import annotations

import dataclasses
import math
import os

from cam4docc.config import ConfigError, GridConfig, load_section, resolve_config_path
from cam4docc.geometry import GeometryError, VoxelGrid

#: The normalisations a model's 3D parts can use (``ModelConfig.norm_3d``; the layers are
#: ``cam4docc.models.voxel_encoder.NORMS_3D``).
NORMS_3D_NAMES: tuple[str, ...] = ("batch", "instance")

#: The six nuScenes surround cameras, in the reference implementation's order.
NUSCENES_CAMERAS: tuple[str, ...] = (
    "CAM_FRONT_LEFT",
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_BACK_LEFT",
    "CAM_BACK",
    "CAM_BACK_RIGHT",
)


#: ``LossConfig.reduction`` choices.
LOSS_REDUCTIONS = ("per_frame", "pooled")
#: ``ModelConfig.warp`` choices: one trilinear resampling of the whole volume (ours), the
#: reference's nearest-voxel scatter (``cam4docc.models.reference_voxel.nearest_warp``), or
#: OccProphet's (``cam4docc.models.occprophet_voxel.occprophet_warp``; ``name: occprophet`` only).
WARPS = ("resample", "nearest", "occprophet")
#: ``ModelConfig.pose_encoding`` choices.
POSE_ENCODINGS = ("relative_pose", "reference")

#: ``ModelConfig.semantic`` choices.
SEMANTIC_MODES = ("none", "aux", "lift")


@dataclasses.dataclass
class LossConfig:
    """Eq. 4 of the paper: mean over t of (occupancy_weight CE + flow_weight smooth-L1) plus
    depth_weight x the depth loss at t = 0 (and, ours, lovasz_weight x Lovasz-softmax per frame)."""

    occupancy_weight: float = 0.5
    flow_weight: float = 0.05
    depth_weight: float = 0.5
    #: Weight of the image-space class cross-entropy (``model.semantic`` "aux" / "lift" only).
    semantic_weight: float = 1.0
    #: Cross-entropy weight of class id k (0 free/other, 1 GMO, 2 GSO); the first num_classes are
    #: used. GSO stays at 1, not the reference's 5: at 5 it starves GMO (docs/training.md, "Class weights").
    class_weights: tuple[float, ...] = (1.0, 5.0, 1.0)
    ignore_index: int = 255
    #: Smooth-L1 transition point, in model-voxel units.
    flow_beta: float = 1.0
    #: "bce": BEVDepth's binary cross-entropy on the softmaxed depth distribution;
    #: "ce": categorical cross-entropy on the depth logits.
    depth_loss: str = "bce"
    #: How the occupancy and flow terms average over frames: "per_frame" (Eq. 4: the mean over t of
    #: each frame's mean) or "pooled" (the reference's: one mean over the voxels of all frames, so a
    #: frame with more GMO voxels weighs more in the flow term).
    reduction: str = "per_frame"
    #: Weight of the Lovasz-softmax term (Berman et al. 2018: a convex surrogate of 1 - IoU per
    #: class, ``OCFNetLoss.lovasz_loss``), added per output frame beside the cross-entropy; 0: off
    #: (the paper's Eq. 4). Always per frame, also with ``reduction: pooled``.
    lovasz_weight: float = 0.0
    #: Which frames the Lovasz term scores: "all" (every output frame, within Eq. 4's mean over t)
    #: or "present" (the t = 0 frame only: lovasz_weight x its Lovasz, added like the image terms).
    lovasz_frames: str = "all"
    #: Weight of t = 0 in the mean over t of the occupancy cross-entropy (``reduction: per_frame``):
    #: 1 is Eq. 4; T (the output frames, t = 0..Nf) gives the present the weight the static world's
    #: loss gives its only frame, the future frames keeping theirs (docs/training.md, "The present's weight").
    present_weight: float = 1.0

    def __post_init__(self) -> None:
        if self.reduction not in LOSS_REDUCTIONS:
            raise ConfigError(f"model.loss.reduction: {self.reduction!r} is not one of {list(LOSS_REDUCTIONS)}")
        for name in ("occupancy_weight", "flow_weight", "depth_weight", "semantic_weight", "lovasz_weight",
                     "present_weight"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ConfigError(f"model.loss.{name}: must be finite and >= 0, got {getattr(self, name)}")
        if any(w < 0 for w in self.class_weights):
            raise ConfigError(f"model.loss.class_weights: must be >= 0, got {list(self.class_weights)}")
        if self.flow_beta <= 0:
            raise ConfigError(f"model.loss.flow_beta: must be > 0, got {self.flow_beta}")
        if self.lovasz_frames not in ("all", "present"):
            raise ConfigError(f"model.loss.lovasz_frames: {self.lovasz_frames!r} is not one of ['all', 'present']")
        if self.present_weight != 1.0 and self.reduction != "per_frame":
            raise ConfigError(f"model.loss.present_weight: {self.present_weight} needs reduction: per_frame "
                              f"(the pooled mean has no per-frame term to weigh), got {self.reduction!r}")
        if self.depth_loss not in ("bce", "ce"):
            raise ConfigError(f"model.loss.depth_loss: {self.depth_loss!r} is not one of ['bce', 'ce']")


@dataclasses.dataclass
class BEVConfig:
    """PowerBEV-3D only (``name: bev_ocfnet``, ``cam4docc.models.baselines.bev_ocfnet``): the BEV
    GMO cells are replicated along z over the height band [z_low, z_high] (metres, present
    LIDAR_TOP frame). The LiDAR is 1.84 m above the ground in nuScenes (and the synthetic world),
    so the ground is at z = -1.84; the default band reaches 2.2 m above it (cars, pedestrians
    and vans; buses and trucks are taller). The band is realised at model resolution: a model
    voxel belongs to it when its centre lies within [z_low, z_high]."""

    z_low: float = -1.84
    z_high: float = 0.36

    def __post_init__(self) -> None:
        if not self.z_low < self.z_high:
            raise ConfigError(f"model.bev: need z_low < z_high, got {self.z_low}, {self.z_high}")


@dataclasses.dataclass
class OccProphetConfig:
    """OccProphet only (``name: occprophet``, ``cam4docc.models.occprophet``): its Observer /
    Forecaster / Refiner per stream. Defaults are its released configs' (``trans_embed_dims`` 32,
    32 channels per attention head, 7 x 7 windows, three UNet levels)."""

    embed_channels: int = 32  # the UNets' channels at full resolution (x 2 per level)
    channels_per_head: int = 32  # attention heads = channels / channels_per_head (at least 1)
    window_size: int = 7  # the BEV window attention's windows, cells
    levels: int = 3  # UNet downsamplings (the grid is zero-padded to a multiple of 2^levels)
    observer_kernel: int = 3  # the Observer's input projection (a conv3d of this kernel)
    height_kernel: int = 3  # HybridFusion's conv1d along z
    #: HybridFusion's output plus its input (its configs: false, the fused BEV + height only).
    fusion_residual: bool = False
    #: The Forecaster's scene-conditioned kernel size (its configs: 1 x 1 x 1).
    generator_kernel: int = 1
    #: Build the Forecaster's temporal attention that its forward never runs (``leave_attn_unused``,
    #: true in its configs, so its checkpoints hold those weights).
    unused_generator_attention: bool = True

    def __post_init__(self) -> None:
        for key in ("embed_channels", "channels_per_head", "window_size", "levels", "observer_kernel",
                    "height_kernel", "generator_kernel"):
            if getattr(self, key) < 1:
                raise ConfigError(f"model.occprophet.{key}: must be >= 1, got {getattr(self, key)}")
        for key in ("observer_kernel", "height_kernel", "generator_kernel"):
            if getattr(self, key) % 2 == 0:
                raise ConfigError(f"model.occprophet.{key}: must be odd, got {getattr(self, key)}")


@dataclasses.dataclass
class PowerBEVConfig:
    """PowerBEV only (``name: powerbev``, ``cam4docc.models.baselines.powerbev_net``): its BEV grid in
    the ego frame and its temporal model, PowerBEV's ``config.py`` names in brackets. The image size,
    depth bins (``arange`` starts), context channels and stride are ``ModelConfig``'s."""

    trunk: str = "efficientnet_b4"  # MODEL.ENCODER.NAME (efficientnet_b0 | efficientnet_b4)
    x_bound: tuple[float, float, float] = (-50.0, 50.0, 0.5)  # LIFT.X_BOUND: forward, metres
    y_bound: tuple[float, float, float] = (-50.0, 50.0, 0.5)  # LIFT.Y_BOUND: left
    z_bound: tuple[float, float, float] = (-10.0, 10.0, 20.0)  # LIFT.Z_BOUND: one cell
    features: tuple[int, ...] = (16, 24, 32, 48, 64)  # MODEL.STCONV.NUM_FEATURES
    blocks: int = 3  # MODEL.STCONV.NUM_BLOCKS
    latent: int = 16  # MODEL.STCONV.LATENT_DIM
    bn_momentum: float = 0.05  # MODEL.BN_MOMENTUM (powerbev.yml)
    class_weights: tuple[float, float] = (1.0, 2.0)  # SEMANTIC_SEG.WEIGHTS
    top_k_ratio: float = 0.25  # SEMANTIC_SEG.TOP_K_RATIO (USE_TOP_K; 1: every cell)
    future_discount: float = 0.95  # FUTURE_DISCOUNT
    #: LIDAR_TOP in the ego frame (x, y, z metres, yaw degrees): our batches are in the LiDAR
    #: frame, PowerBEV's BEV in the ego frame. nuScenes' calibration (and the synthetic world's).
    lidar_in_ego: tuple[float, float, float, float] = (0.943713, 0.0, 1.84023, -90.0)
    #: PowerBEV-3D's lifting (the reference's eval_lifted_2d.py): the BEV instance maps resampled
    #: to ``lift_voxel`` cells, stacked at the height indices [low, high) x lift_voxel metres
    #: above the ego origin.
    lift_voxel: float = 0.2
    lift_heights: tuple[int, int] = (-1, 9)
    #: Where its instance post-processing finds the centres: PowerBEV's frame t = -1 (true, its
    #: code; PowerBEV trains that frame) or the present (false: our labels start at t = 0, so a
    #: model trained by cam4docc leaves t = -1 unsupervised and its centres there are noise).
    #: ``convert-checkpoint --from powerbev`` sets it true for PowerBEV's own weights.
    centres_from_past: bool = False

    def __post_init__(self) -> None:
        for key in ("x_bound", "y_bound", "z_bound"):
            low, high, step = getattr(self, key)
            if not (low < high and step > 0):
                raise ConfigError(f"model.powerbev.{key}: need min < max and step > 0, got {list(getattr(self, key))}")
        if round((self.z_bound[1] - self.z_bound[0]) / self.z_bound[2]) != 1:
            raise ConfigError(
                f"model.powerbev.z_bound: PowerBEV's projection needs one z cell, got {list(self.z_bound)}")
        if min(self.features) < 1 or self.blocks < 1 or self.latent < 4 or self.latent % 4:
            raise ConfigError("model.powerbev: features and blocks must be >= 1, latent a multiple of 4")
        if not 0 < self.top_k_ratio <= 1:
            raise ConfigError(f"model.powerbev.top_k_ratio: must be in (0, 1], got {self.top_k_ratio}")


SPC_STAGES = ("depth", "forecast_range", "forecast_chamfer", "segment")


@dataclasses.dataclass
class SPCConfig:
    """SPC only (``name: spc``, ``cam4docc.models.baselines.spc``): depth -> pseudo points ->
    range-image forecast -> range-image segmentation -> voxels. ``stage`` picks the part that
    trains and its loss (the others are frozen); ``init_from`` is the previous stage's
    checkpoint, loaded at the first training step. Range images are ``range_image`` = (H_r,
    W_r) pixels over the elevation ``fov_degrees`` (down, up), about the present LIDAR_TOP
    origin, ranges up to ``max_range`` metres. See docs/baselines.md."""

    stage: str = "depth"
    init_from: str | None = None
    point_stride: int = 1  # pseudo points every point_stride feature cells (image / feature_stride)
    range_image: tuple[int, int] = (32, 1024)
    fov_degrees: tuple[float, float] = (-25.0, 15.0)
    max_range: float = 60.0
    forecast_channels: int = 32
    segment_channels: int = 32
    mask_threshold: float = 0.5  # forecast pixels with validity probability above it hold a point
    mask_weight: float = 1.0  # weight of the validity BCE beside the range / Chamfer loss
    chamfer_points: int = 2048  # target points per frame for the Chamfer loss (random subset)

    def __post_init__(self) -> None:
        if self.stage not in SPC_STAGES:
            raise ConfigError(f"model.spc.stage: {self.stage!r} is not one of {list(SPC_STAGES)}")
        height, width = self.range_image
        if height <= 0 or width <= 0 or height % 4 or width % 4:
            raise ConfigError(f"model.spc.range_image: {list(self.range_image)} must be positive multiples of 4")
        if not self.fov_degrees[0] < self.fov_degrees[1]:
            raise ConfigError(f"model.spc.fov_degrees: need down < up, got {list(self.fov_degrees)}")
        for key in ("point_stride", "forecast_channels", "segment_channels", "chamfer_points"):
            if getattr(self, key) < 1:
                raise ConfigError(f"model.spc.{key}: must be >= 1, got {getattr(self, key)}")
        if self.max_range <= 0 or not 0 < self.mask_threshold < 1 or self.mask_weight < 0:
            raise ConfigError("model.spc: need max_range > 0, 0 < mask_threshold < 1, mask_weight >= 0")


@dataclasses.dataclass
class ModelConfig:
    """OCFNet. Defaults are the paper's configuration (cam4docc/configs/models/paper.yaml)."""

    name: str = "ocfnet"
    # ---- input spec (the data loader follows it)
    image_size: tuple[int, int] = (896, 1600)  # H, W after resize / crop, pixels
    cameras: tuple[str, ...] = NUSCENES_CAMERAS
    num_past: int = 2
    num_future: int = 4
    num_classes: int = 2  # 2 for tasks 1/2, 3 for tasks 3/4 (the engine sets it from the task)
    grid: GridConfig = dataclasses.field(default_factory=GridConfig)  # the full 0.2 m grid
    voxel_factor: int = 4  # model voxel = voxel_factor x grid.voxel_size (paper: 128 x 128 x 10)
    depth_bins: tuple[float, float, float] = (2.0, 58.0, 0.5)  # min, max, step, metres
    feature_stride: int = 16  # image feature stride, pixels
    # ---- image encoder
    image_encoder: str = "resnet50_fpn"
    fpn_channels: int = 128  # per FPN level; the 4 levels are concatenated at feature_stride
    pretrained_path: str | None = None  # a local torchvision ResNet state dict (.pth)
    # "imagenet": the trunk starts from torchvision's ImageNet weights (IMAGENET1K_V1, through its
    # weights API: downloaded into the torch cache on first use); pretrained_path, if set, wins
    pretrained: str | None = None
    # ---- lifting (LSS)
    #: How image features reach the voxels: "splat" (LSS and the paper: each frustum point's depth
    #: x context scattered into its voxel) or "sample" (ours: each voxel reads the depth x context
    #: at its own pixel and depth, ``cam4docc.models.voxel_sampling``; ``lift_stride`` and
    #: ``voxel_pooling`` are the splat's and refused with it).
    lifting: str = "splat"
    depth_net: str = "bevdepth"
    depth_net_channels: int = 512
    depth_net_blocks: int = 3
    context_channels: int = 64  # c: voxel feature channels per frame
    #: Pixel step of the frustum points (input-image pixels; None: feature_stride, one point per
    #: feature cell and depth bin). A smaller step bilinearly upsamples the depth distribution and
    #: the context to it before the outer product: on coarse feature maps one point per cell leaves
    #: most far voxels without any feature (tiny preset, 8 x 14 cells: half the GMO voxels of the
    #: model grid received no frustum point; docs/training.md, "Probing the pipeline").
    lift_stride: int | None = None
    #: How the frustum points' features are pooled into voxels: "sum" (LSS and the paper: a voxel's
    #: features grow with the number of rays through it, ~1 / distance^2) or "mean" (divided by the
    #: voxel's number of frustum points: the same object gives the same features near and far).
    voxel_pooling: str = "sum"
    #: Image-space class supervision (ours, not the paper's): "none"; "aux": a 1 x 1 conv on the
    #: image features predicts each t = 0 feature cell's class (free/other, GMO[, GSO]), trained
    #: with ``loss.semantic_weight`` on the model-grid label under the cell's nearest LiDAR point;
    #: "lift": its class probabilities are also lifted beside the context (num_classes more voxel
    #: channels per frame). See docs/training.md, "Probing the pipeline".
    semantic: str = "none"
    #: With ``lifting=sample`` and ``semantic=lift``: also lift the class probabilities seen along
    #: each voxel's rays, without the depth weight, at this many heights through the voxel
    #: (num_classes x ray_heights more voxel channels per frame; 0: none).
    ray_heights: int = 0
    # ---- multi-frame aggregation
    warp_past: bool = True  # resample past volumes into the present frame
    pose_channels: bool = True  # concatenate the 6-DoF relative pose per frame
    #: Concatenate each voxel's centre (x, y, z scaled to [-1, 1] over the grid, present frame) once
    #: to F_pm (ours, not the paper's): a convolution does not know where the ego vehicle is, so it
    #: cannot tell which way "behind a seen surface" (away from the cameras) points.
    coordinate_channels: bool = False
    # ---- future state prediction (one stream each for occupancy and flow)
    voxel_encoder: str = "resnet18_3d"
    voxel_channels_per_frame: tuple[int, int, int, int] = (32, 64, 128, 256)  # c_i
    voxel_encoder_strides: tuple[int, int, int, int] = (1, 2, 2, 2)
    predictor: str = "residual_3d"
    predictor_blocks: tuple[int, int, int] = (2, 1, 2)
    predictor_kernel: tuple[int, int, int] = (3, 3, 1)
    decoder: str = "fpn_3d"
    decoder_channels_per_frame: int = 32
    separate_flow_stream: bool = True
    # ---- the reference's network (the ocfnet-v1.* presets; cam4docc/models/README.md, "Reference presets")
    #: Heads: "frame" (one 1 x 1 x 1 conv head on the decoder's finest scale) or "multiscale" (the
    #: reference's: per-scale convs fused by learned softmax weights; needs decoder fpn_3d_reference).
    head: str = "frame"
    #: Output frames before the present (the reference predicts n_future_frames_plus = Nf + 2
    #: frames, t = -1..Nf: 1). They are ``occupancy_logits_past`` / ``flow_past``; the loss reads
    #: them only where the batch has ``labels_past`` (our data loader gives t = 0..Nf).
    num_past_outputs: int = 0
    #: Kernel of the voxel encoder's stem conv (3: ours; 1: the reference's channel projection).
    voxel_stem_kernel: int = 3
    #: "resample" (ours) or "nearest": the reference's warp (voxel corners moved to the nearest
    #: voxel, a t = -2 translation converted to voxels twice; ``warp_last_chunk`` below).
    warp: str = "resample"
    #: With ``warp: nearest``: also write the last of the reference's 32 chunks (it does not: the
    #: highest-x slab of each past volume stays zero).
    warp_last_chunk: bool = False
    #: With ``warp: nearest``: the gradient of each warped past voxel multiplied by the size of the
    #: chunk that writes it (~ kept voxels / 32), as the reference's backward gives it (its batch
    #: index broadcasts each chunk's write n x n); the forward is unchanged.
    warp_chunk_gradient: bool = False
    #: The 6 pose channels per frame: "relative_pose" (the batch's, frame t in frame t-1, metres,
    #: z-y-x angles) or "reference" (computed from present_from_lidar as the reference does: frame
    #: t-1 in frame t, its x-y-z angles, the present's translation in voxels).
    pose_encoding: str = "relative_pose"
    #: mmdet's ResNet ``frozen_stages=0`` (the reference): the trunk's stem conv and BatchNorm are
    #: not trained (``image_encoder: resnet50_secondfpn`` only).
    frozen_stem: bool = False
    #: Normalisation of every 3D part (voxel encoder, predictor, decoder, heads): "batch" (the
    #: paper's BatchNorm3d) or "instance" (each volume's own statistics at train and test; for
    #: one sample per batch, see ``cam4docc.models.voxel_encoder.NORMS_3D``).
    norm_3d: str = "batch"
    #: Initial class frequencies (free, GMO, GSO; the first num_classes are used): the occupancy
    #: head's bias starts at their logs, so training does not spend its first hundreds of steps
    #: learning that most voxels are free. None: torch's default init (the paper says nothing).
    occupancy_prior: tuple[float, ...] | None = None
    #: The forecast's decision rule (``cam4docc.models.decision``): the argmax of the occupancy
    #: logits - logit_adjustment x log(loss.class_weights), at prediction and validation only (the
    #: loss sees the raw logits). 0: the paper's argmax; 1: the argmax of the posterior without
    #: the class weighting. A checkpoint carries it; docs/training.md, "The decision rule".
    logit_adjustment: float = 0.0
    #: Recompute the residual blocks' activations in the backward (the reference's ``with_cp``):
    #: less training memory for x1.06-1.25 the CPU time of a step (docs/training.md) (cam4docc.models.checkpointing).
    checkpointing: bool = False
    bev: BEVConfig = dataclasses.field(default_factory=BEVConfig)  # BEV-OCFNet's height band
    spc: SPCConfig = dataclasses.field(default_factory=SPCConfig)  # the SPC baseline's stages
    powerbev: PowerBEVConfig = dataclasses.field(default_factory=PowerBEVConfig)  # PowerBEV's network
    occprophet: OccProphetConfig = dataclasses.field(default_factory=OccProphetConfig)  # its predictor
    loss: LossConfig = dataclasses.field(default_factory=LossConfig)

    def __post_init__(self) -> None:
        def fail(key: str, problem: str) -> None:
            raise ConfigError(f"model.{key}: {problem}")

        height, width = self.image_size
        if self.feature_stride not in (4, 8, 16, 32):
            fail("feature_stride", f"must be 4, 8, 16 or 32, got {self.feature_stride}")
        if height <= 0 or width <= 0 or height % self.feature_stride or width % self.feature_stride:
            fail(
                "image_size",
                f"{list(self.image_size)} must be positive multiples of feature_stride {self.feature_stride}",
            )
        if self.lift_stride is not None and (
            self.lift_stride < 1 or self.feature_stride % self.lift_stride
        ):
            fail("lift_stride", f"must divide feature_stride {self.feature_stride}, got {self.lift_stride}")
        if self.voxel_pooling not in ("sum", "mean"):
            fail("voxel_pooling", f"must be sum or mean, got {self.voxel_pooling!r}")
        if self.lifting == "sample" and (self.lift_stride is not None or self.voxel_pooling != "sum"):
            fail("lifting", "sample reads every voxel once: lift_stride and voxel_pooling apply to splat only, "
                            f"got lift_stride={self.lift_stride}, voxel_pooling={self.voxel_pooling}")
        if self.ray_heights < 0 or (self.ray_heights > 0 and (self.lifting, self.semantic) != ("sample", "lift")):
            fail("ray_heights", f"needs lifting=sample and semantic=lift and must be >= 0, got {self.ray_heights} "
                                f"(lifting={self.lifting}, semantic={self.semantic})")
        if self.semantic not in SEMANTIC_MODES:
            fail("semantic", f"unknown {self.semantic!r}; choose one of {list(SEMANTIC_MODES)}")
        if not self.cameras:
            fail("cameras", "at least one camera is needed")
        if self.pretrained not in (None, "imagenet"):
            fail("pretrained", f"must be imagenet or null, got {self.pretrained!r}")
        if self.num_past < 0 or self.num_future < 0:
            fail("num_past", f"num_past and num_future must be >= 0, got {self.num_past}, {self.num_future}")
        if self.num_classes < 2:
            fail("num_classes", f"must be >= 2, got {self.num_classes}")
        if len(self.loss.class_weights) < self.num_classes:
            fail("loss.class_weights", f"{len(self.loss.class_weights)} weights for {self.num_classes} classes")
        low, high, step = self.depth_bins
        if not (0 < low < high) or step <= 0 or self.num_depth_bins < 1:
            fail("depth_bins", f"need 0 < min < max and step > 0, got {list(self.depth_bins)}")
        try:
            self.voxel_grid()
        except GeometryError as error:
            fail("voxel_factor", str(error))
        for key in ("fpn_channels", "depth_net_channels", "context_channels", "decoder_channels_per_frame"):
            if getattr(self, key) <= 0:
                fail(key, f"must be > 0, got {getattr(self, key)}")
        if min(self.voxel_channels_per_frame) <= 0 or any(s not in (1, 2) for s in self.voxel_encoder_strides):
            fail("voxel_channels_per_frame", "channels must be > 0 and strides 1 or 2")
        if min(self.predictor_blocks) < 0 or self.predictor_blocks[1] < 1:
            fail("predictor_blocks", f"need >= 0 blocks and >= 1 expanding block, got {list(self.predictor_blocks)}")
        if self.occupancy_prior is not None and (
            len(self.occupancy_prior) < self.num_classes or min(self.occupancy_prior[: self.num_classes]) <= 0
        ):
            fail("occupancy_prior", f"needs {self.num_classes} positive frequencies, got {list(self.occupancy_prior)}")
        if not (math.isfinite(self.logit_adjustment) and self.logit_adjustment >= 0):
            fail("logit_adjustment", f"must be finite and >= 0, got {self.logit_adjustment}")
        if self.logit_adjustment and min(self.loss.class_weights[: self.num_classes]) <= 0:
            fail("logit_adjustment", f"needs positive loss.class_weights, got {list(self.loss.class_weights)}")
        if self.logit_adjustment and self.name == "powerbev":
            fail("logit_adjustment", "PowerBEV-3D decides its own occupancy (its instances, sparse_forecast)")
        if self.norm_3d not in NORMS_3D_NAMES:
            fail("norm_3d", f"unknown {self.norm_3d!r}; choose one of {list(NORMS_3D_NAMES)}")
        self._check_reference_options(fail)
        if any(k % 2 == 0 for k in self.predictor_kernel):
            fail("predictor_kernel", f"sizes must be odd, got {list(self.predictor_kernel)}")

    def _check_reference_options(self, fail) -> None:
        if self.warp not in WARPS:
            fail("warp", f"unknown {self.warp!r}; choose one of {list(WARPS)}")
        if self.warp == "occprophet" and self.name != "occprophet":
            fail("warp", f"occprophet is OccProphet's own warp (name occprophet), got name {self.name!r}")
        if self.pose_encoding not in POSE_ENCODINGS:
            fail("pose_encoding", f"unknown {self.pose_encoding!r}; choose one of {list(POSE_ENCODINGS)}")
        if not 0 <= self.num_past_outputs <= self.num_past:
            fail("num_past_outputs", f"must be in 0..num_past ({self.num_past}), got {self.num_past_outputs}")
        if self.voxel_stem_kernel not in (1, 3):
            fail("voxel_stem_kernel", f"must be 1 or 3, got {self.voxel_stem_kernel}")
        if (self.head == "multiscale") != (self.decoder == "fpn_3d_reference"):
            fail("head", f"multiscale goes with decoder fpn_3d_reference (got head {self.head!r}, "
                         f"decoder {self.decoder!r})")
        if self.head == "multiscale" and self.occupancy_prior is not None:
            fail("occupancy_prior", "the multiscale head's occupancy conv has no bias to start at the prior")

    # ---- derived sizes
    @property
    def num_predicted_frames(self) -> int:
        """Frames the network predicts: ``num_past_outputs`` before the present, then t = 0..Nf."""
        return self.num_past_outputs + self.num_output_frames

    @property
    def num_input_frames(self) -> int:
        """T_in = num_past + 1 (frames t = -Np..0)."""
        return self.num_past + 1

    @property
    def num_output_frames(self) -> int:
        """Nf + 1 (frames t = 0..Nf)."""
        return self.num_future + 1

    @property
    def num_depth_bins(self) -> int:
        low, high, step = self.depth_bins
        return int(round((high - low) / step))

    @property
    def feature_size(self) -> tuple[int, int]:
        """h, w of the image features (pixels / feature_stride)."""
        return self.image_size[0] // self.feature_stride, self.image_size[1] // self.feature_stride

    @property
    def lifted_channels(self) -> int:
        """Voxel feature channels per frame: the context, plus the class probabilities when
        ``semantic`` is "lift" (and their ``ray_heights`` ray samples)."""
        if self.semantic != "lift":
            return self.context_channels
        return self.context_channels + self.num_classes * (1 + self.ray_heights)

    @property
    def frustum_stride(self) -> int:
        """Pixel step of the frustum points (``lift_stride``, by default ``feature_stride``)."""
        return self.feature_stride if self.lift_stride is None else self.lift_stride

    def voxel_grid(self) -> VoxelGrid:
        """The model's voxel grid X' x Y' x Z' (present LIDAR_TOP frame)."""
        return VoxelGrid.from_config(self.grid).coarsen(self.voxel_factor)


def model_preset_path(name_or_path: str | os.PathLike) -> os.PathLike:
    """``paper`` / ``tiny`` / ``efficient`` (cam4docc/configs/models/) or any YAML path with a ``model:``."""
    try:
        return resolve_config_path(f"models/{name_or_path}")
    except ConfigError:
        return resolve_config_path(name_or_path)


def load_model_config(name_or_path: str | os.PathLike, overrides: list[str] | None = None) -> ModelConfig:
    """The ``model:`` section of a preset or YAML file, with ``model.key=value`` overrides."""
    return load_section(ModelConfig, model_preset_path(name_or_path), "model", overrides)
