"""cam4docc.models: OCFNet's parts, assembled by name from a ``ModelConfig``, and its loss.

Parts (each its own module, each chosen by name; an unknown name raises ValueError naming the
choices): ``image_encoder`` (torchvision ResNet + FPN), ``lifting`` (LSS depth net + scatter-add
voxel pooling, ``lifting=splat``; or each voxel sampling its pixel, ``voxel_sampling``,
``lifting=sample``), ``warp`` (past volumes -> present frame, one grid_sample), ``voxel_encoder``
(3D ResNet-18), ``prediction`` (residual 3D blocks 2/1/2, kernel 3 x 3 x 1), ``decoder`` (3D FPN
+ heads), ``ocfnet`` (the assembly), ``losses``, ``upsample`` (chunked trilinear upsampling to
the full grid at prediction time).

CONTRACT with the data loader and the engine
--------------------------------------------
Config: ``ModelConfig`` (``cam4docc.models.config``), with the input spec the data loader follows:
``image_size`` (H, W after resize / crop), ``cameras`` (channel names, the six by default),
``num_past`` (2), ``num_future`` (4), ``num_classes`` (2 for tasks 1/2, 3 for tasks 3/4; the engine
sets it), ``grid`` (the full 0.2 m grid, a ``GridConfig``), ``voxel_factor`` (model voxel =
voxel_factor x 0.2 m; paper 4 -> 128 x 128 x 10), ``depth_bins`` (min, max, step metres),
``feature_stride`` (paper 16), channel settings, part names, and ``loss: LossConfig``.
Presets: ``cam4docc/configs/models/{paper,tiny,efficient}.yaml``, top-level key ``model:``; load with
``config.load_section(ModelConfig, path, "model", overrides)`` or ``load_model_config(name)``.

``build_model(cfg) -> nn.Module``; ``model(batch) -> outputs``. ``batch`` is a dict, float32
unless noted, T_in = num_past + 1 frames ordered t = -Np..0, N cameras:

    images             B x T_in x N x 3 x H x W   ImageNet-normalised
    intrinsics         B x T_in x N x 3 x 3       pixels, adjusted for resize / crop
    lidar_from_camera  B x T_in x N x 4 x 4       that frame's LIDAR_TOP <- camera, metres
    present_from_lidar B x T_in x 4 x 4           present LIDAR_TOP <- frame-t LIDAR_TOP
    relative_pose      B x T_in x 6               frame t relative to t-1 via
                                                  geometry.transform_to_pose_vector; zeros at t=-Np
    ego_from_lidar     B x T_in x 4 x 4           that frame's ego <- LIDAR_TOP (LiDAR calibration,
                                                  metres); optional: absent for roots built before it
                                                  was stored (a model needing it falls back to its config)
    depth              B x N x H x W              t = 0 LiDAR depth, metres, 0 = no point
    labels             B x (Nf+1) x X' x Y' x Z'  int64 at model resolution (0..C-1, 255 ignore)
    flow               B x (Nf+1) x 3 x X' x Y' x Z'  model-voxel units (metres / model voxel)
    flow_mask          B x (Nf+1) x X' x Y' x Z'  bool, GMO voxels that have flow

(the model reads the first five, PowerBEV also ego_from_lidar; the loss reads depth, labels, flow,
flow_mask). ``outputs``:

    occupancy_logits   B x (Nf+1) x C x X' x Y' x Z'
    flow               B x (Nf+1) x 3 x X' x Y' x Z'  model-voxel units
    depth_logits       B x N x D x h x w          t = 0, h x w = image / feature_stride
    semantic_logits    B x N x C x h x w          t = 0 image-space classes (``semantic`` on only)

Grid X' x Y' x Z' = ``cfg.voxel_grid()`` = ``VoxelGrid.from_config(cfg.grid).coarsen(voxel_factor)``,
in the present LIDAR_TOP frame.

Loss: ``OCFNetLoss(cfg.loss, cfg.depth_bins, cfg.voxel_grid())`` (or ``build_loss(cfg)``);
``loss(outputs, batch) -> {"total", "occupancy", "flow", "depth", "semantic"}`` scalar tensors (Eq. 4).
Prediction: ``decision_logits(logits, cfg)`` (the decision rule, ``model.logit_adjustment``),
then ``upsample_to_grid(scores, full_shape, chunk_size, flow=None)`` -> uint8 classes on the full
grid (and the flow), memory bounded by the chunk size.
"""

from cam4docc.models import baselines, occprophet  # noqa: E402,F401  (register the baselines and their losses, OccProphet)
from cam4docc.models.config import LossConfig, ModelConfig, load_model_config, model_preset_path
from cam4docc.models.decision import decision_logits
from cam4docc.models.losses import OCFNetLoss, build_loss
from cam4docc.models.ocfnet import OCFNet, build_model, expected_input_shapes
from cam4docc.models.upsample import occupied_classes_sparse, sample_upsampled, upsample_to_grid

__all__ = [
    "LossConfig",
    "ModelConfig",
    "OCFNet",
    "OCFNetLoss",
    "build_loss",
    "build_model",
    "decision_logits",
    "expected_input_shapes",
    "load_model_config",
    "model_preset_path",
    "upsample_to_grid",
    "sample_upsampled",
    "occupied_classes_sparse",
]
