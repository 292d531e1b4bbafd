"""OCFNet parts: shapes of every module, the warp against closed-form transforms, voxel pooling
against a slow reference, lifting geometry, registries, presets, pretrained weights."""

import math

import numpy as np
import pytest
import torch

from cam4docc import geometry as geo
from cam4docc.config import ConfigError, GridConfig
from cam4docc.models import ModelConfig, build_model, expected_input_shapes, load_model_config
from cam4docc.models.config import NORMS_3D_NAMES
from cam4docc.models.decoder import FPNDecoder3d, FrameHead
from cam4docc.models.image_encoder import PretrainedWeightsError, TrunkFPNEncoder, build_image_encoder
from cam4docc.models.lifting import LiftSplat, frustum_pixels_and_depths, voxel_pool
from cam4docc.models.prediction import ResidualPredictor
from cam4docc.models.voxel_encoder import NORMS_3D, ResNet18Encoder3d, conv_norm_relu_3d, norm_3d
from cam4docc.models.warp import voxel_centres, warp_to_present

torch.set_num_threads(1)  # the test machine is shared; more threads only contend

SMALL_GRID = GridConfig(lower=(-6.4, -6.4, -1.6), upper=(6.4, 6.4, 1.6), voxel_size=0.2)  # 64 x 64 x 16


def small_config(**changes) -> ModelConfig:
    """A model small enough for unit tests: 2 cameras, 32 x 48 images, a 16 x 16 x 4 grid."""
    settings = dict(
        image_size=(32, 48), cameras=("CAM_FRONT", "CAM_BACK"), grid=SMALL_GRID, voxel_factor=4,
        depth_bins=(1.0, 9.0, 1.0), feature_stride=8, image_encoder="mobilenet_v3_small_fpn", fpn_channels=8,
        depth_net_channels=16, depth_net_blocks=1, context_channels=4, voxel_channels_per_frame=(2, 4, 4, 8),
        decoder_channels_per_frame=4,
    )
    settings.update(changes)
    return ModelConfig(**settings)


def random_batch(cfg: ModelConfig, batch_size: int = 1, seed: int = 0) -> dict:
    generator = torch.Generator().manual_seed(seed)
    shapes = expected_input_shapes(cfg, batch_size)
    batch = {"images": torch.randn(shapes["images"], generator=generator)}
    height, width = cfg.image_size
    intrinsic = torch.tensor([[20.0, 0.0, width / 2], [0.0, 20.0, height / 2], [0.0, 0.0, 1.0]])
    batch["intrinsics"] = intrinsic.expand(shapes["intrinsics"]).clone()
    forward = torch.tensor([[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.5], [0.0, 0.0, 0.0, 1.0]])
    cameras = [forward, torch.diag(torch.tensor([-1.0, -1.0, 1.0, 1.0])) @ forward]  # front, back
    lidar_from_camera = torch.stack([cameras[i % 2] for i in range(len(cfg.cameras))])
    batch["lidar_from_camera"] = lidar_from_camera.expand(shapes["lidar_from_camera"]).clone()
    ego = [torch.from_numpy(geo.make_transform(geo.yaw_to_matrix(0.05 * t), [1.0 * t, 0.2 * t, 0.0])).float()
           for t in range(-cfg.num_past, 1)]
    batch["present_from_lidar"] = torch.stack(ego).expand(shapes["present_from_lidar"]).clone()
    batch["relative_pose"] = torch.zeros(shapes["relative_pose"])
    return batch


# --------------------------------------------------------------------------- module shapes
@pytest.mark.parametrize("encoder", ["mobilenet_v3_small_fpn", "resnet18_fpn"])
@pytest.mark.parametrize("stride", [8, 16])
def test_image_encoder_shapes(encoder, stride):
    cfg = small_config(image_encoder=encoder, feature_stride=stride, image_size=(32, 64))
    module = build_image_encoder(cfg)
    features = module(torch.randn(2, 3, 32, 64))
    assert features.shape == (2, 4 * cfg.fpn_channels, 32 // stride, 64 // stride)
    assert torch.isfinite(features).all()


def test_paper_image_encoder_shape_on_meta():
    cfg = load_model_config("paper")
    with torch.device("meta"):
        features = build_image_encoder(cfg)(torch.empty(1, 3, 896, 1600))
    assert features.shape == (1, 512, 56, 100)


def test_voxel_encoder_predictor_decoder_head_shapes():
    encoder = ResNet18Encoder3d(21, (6, 12, 12, 24), (1, 2, 2, 2))
    scales = encoder(torch.randn(2, 21, 16, 12, 5))
    assert [tuple(s.shape) for s in scales] == [(2, 6, 16, 12, 5), (2, 12, 8, 6, 3), (2, 12, 4, 3, 2), (2, 24, 2, 2, 1)]
    predictor = ResidualPredictor((6, 12, 12, 24), (10, 20, 20, 40), (2, 1, 2), (3, 3, 1))
    future = predictor(scales)
    assert [tuple(f.shape) for f in future] == [
        (2, 10, 16, 12, 5),
        (2, 20, 8, 6, 3),
        (2, 20, 4, 3, 2),
        (2, 40, 2, 2, 1),
    ]
    decoded = FPNDecoder3d((10, 20, 20, 40), 15)(future)
    assert decoded.shape == (2, 15, 16, 12, 5)
    head = FrameHead(5, 3, 4)
    assert head(decoded).shape == (2, 5, 4, 16, 12, 5)


def test_instance_norm_trains_as_batch_norm_at_one_sample_and_predicts_as_it_trains():
    torch.manual_seed(0)
    batch_layer, instance_layer = (conv_norm_relu_3d(3, 4, 3, norm=kind) for kind in ("batch", "instance"))
    with torch.no_grad():
        batch_layer[1].weight.uniform_(0.5, 1.5)
        batch_layer[1].bias.uniform_(-0.5, 0.5)
    instance_layer.load_state_dict(batch_layer.state_dict(), strict=False)  # same conv and affine weights
    volumes = [torch.randn(1, 3, 6, 5, 4) * scale + shift for scale, shift in ((1.0, 0.0), (3.0, 2.0), (0.5, -1.0))]
    for x in volumes:  # training at one sample per batch: the same function
        assert torch.allclose(batch_layer(x), instance_layer(x), atol=1e-5)
    batch_layer.eval()
    instance_layer.eval()
    x = volumes[1]
    assert torch.allclose(instance_layer(x), instance_layer.train()(x), atol=1e-6)  # test = train
    # running averages differ: measured 133-241 x the 1e-2 tolerance apart (seeds 0-2, 1/2 threads, mkldnn on/off)
    assert not torch.allclose(batch_layer(x), instance_layer(x), atol=1e-2)


def test_norm_3d_names_and_unknown_norm():
    assert set(NORMS_3D) == set(NORMS_3D_NAMES)
    assert isinstance(norm_3d("instance", 4), torch.nn.InstanceNorm3d)
    with pytest.raises(ValueError, match="unknown 'layer'"):
        norm_3d("layer", 4)
    with pytest.raises(ConfigError, match="model.norm_3d"):
        small_config(norm_3d="layer")
    model = build_model(small_config(norm_3d="instance"))
    assert not any(isinstance(m, torch.nn.BatchNorm3d) for m in model.modules())
    assert load_model_config("tiny").norm_3d == "instance" and load_model_config("paper").norm_3d == "batch"


def test_ocfnet_outputs_and_gradients():
    cfg = small_config()
    model = build_model(cfg)
    outputs = model(random_batch(cfg, batch_size=2))
    nx, ny, nz = cfg.voxel_grid().shape
    assert (nx, ny, nz) == (16, 16, 4)
    assert outputs["occupancy_logits"].shape == (2, 5, 2, nx, ny, nz)
    assert outputs["flow"].shape == (2, 5, 3, nx, ny, nz)
    assert outputs["depth_logits"].shape == (2, 2, 8, 4, 6)
    assert all(torch.isfinite(v).all() for v in outputs.values())
    (outputs["occupancy_logits"].sum() + outputs["flow"].sum()).backward()
    assert model.image_encoder.trunk.features[0][0].weight.grad.abs().sum() > 0  # through lifting + warp


def test_ocfnet_variants_shared_stream_no_warp_no_pose_three_classes():
    cfg = small_config(separate_flow_stream=False, warp_past=False, pose_channels=False, num_classes=3,
                       depth_net="lss", num_past=1, num_future=2)
    model = build_model(cfg)
    assert model.flow_stream is None
    outputs = model(random_batch(cfg))
    assert outputs["occupancy_logits"].shape == (1, 3, 3, 16, 16, 4)
    assert outputs["flow"].shape == (1, 3, 3, 16, 16, 4)


def test_coordinate_channels_are_the_voxel_centres_scaled_to_the_grid():
    from cam4docc.models.ocfnet import coordinate_volume

    coordinates = coordinate_volume((4, 2, 1))
    assert coordinates.shape == (3, 4, 2, 1)
    torch.testing.assert_close(coordinates[0, :, 0, 0], torch.tensor([-0.75, -0.25, 0.25, 0.75]))
    torch.testing.assert_close(coordinates[1, 0, :, 0], torch.tensor([-0.5, 0.5]))
    assert (coordinates[2] == 0).all()
    cfg = small_config(coordinate_channels=True)
    model = build_model(cfg)
    assert model.occupancy_stream.encoder.stem[0].in_channels == 3 * (cfg.context_channels + 6) + 3
    assert model(random_batch(cfg))["occupancy_logits"].shape == (1, 5, 2, 16, 16, 4)


def test_bad_batch_and_unknown_names_fail_loudly():
    cfg = small_config()
    model = build_model(cfg)
    batch = random_batch(cfg)
    batch["intrinsics"] = batch["intrinsics"][:, :2]
    with pytest.raises(ValueError, match="intrinsics"):
        model(batch)
    with pytest.raises(ValueError, match="choices: .*ocfnet"):
        build_model(small_config(name="ocfnett"))
    with pytest.raises(ValueError, match="image encoder 'resnet51_fpn'.*resnet50_fpn"):
        build_model(small_config(image_encoder="resnet51_fpn"))
    with pytest.raises(ValueError, match="depth net"):
        build_model(small_config(depth_net="nope"))


# --------------------------------------------------------------------------- lifting
def test_voxel_pool_matches_slow_reference():
    grid = geo.VoxelGrid((-2.0, -2.0, -1.0), (2.0, 2.0, 1.0), 0.5)  # 8 x 8 x 4
    generator = torch.Generator().manual_seed(1)
    points = torch.rand(3, 200, 3, generator=generator) * 6 - 3  # many outside the grid
    features = torch.randn(3, 200, 5, generator=generator)
    volume_of_image = torch.tensor([0, 1, 0])
    pooled = voxel_pool(features, points, grid, 2, volume_of_image)
    expected = np.zeros((2, 5, *grid.shape))
    for image in range(3):
        index = grid.point_to_index(points[image].numpy())
        for point, (i, j, k) in enumerate(index):
            if grid.in_range(np.array([[i, j, k]]))[0]:
                expected[volume_of_image[image], :, i, j, k] += features[image, point].numpy()
    np.testing.assert_allclose(pooled.numpy(), expected, atol=1e-5)


def test_voxel_pool_with_no_point_in_range_is_zero():
    grid = geo.VoxelGrid((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0), 0.5)
    pooled = voxel_pool(torch.ones(1, 4, 2), torch.full((1, 4, 3), 10.0), grid, 1, torch.zeros(1, dtype=torch.long))
    assert pooled.shape == (1, 2, 4, 4, 4) and pooled.abs().sum() == 0


@pytest.mark.parametrize("lift_stride, pooling", [(None, "sum"), (4, "sum"), (2, "sum"), (None, "mean"), (2, "mean")])
def test_lifting_puts_depth_mass_where_numpy_geometry_says(lift_stride, pooling):
    """A depth net that is certain of bin k and outputs context 1: each frustum point of that bin
    adds 1 to the voxel that cam4docc.geometry's numpy transforms put it in, at the feature cells
    or, with ``lift_stride``, at every finer pixel cell (the upsampled maps are constant too);
    ``mean`` pooling divides by the voxel's number of frustum points of every bin."""
    cfg = small_config(lift_stride=lift_stride, voxel_pooling=pooling)
    lifting = LiftSplat(cfg, in_channels=4)
    bins, (h, w), k = cfg.num_depth_bins, cfg.feature_size, 2

    class CertainDepth(torch.nn.Module):
        def forward(self, features, cameras):
            depth = torch.full((features.shape[0], bins, h, w), -1e4)
            depth[:, k] = 0.0
            return depth, torch.ones(features.shape[0], cfg.context_channels, h, w)

    lifting.depth_net = CertainDepth()
    batch = random_batch(cfg)
    intrinsics, lidar_from_camera = batch["intrinsics"][0, 0], batch["lidar_from_camera"][0, 0]
    volumes, _ = lifting(torch.zeros(2, 4, h, w), intrinsics, lidar_from_camera, num_volumes=1)
    grid = cfg.voxel_grid()
    expected, counts = np.zeros(grid.shape), np.zeros(grid.shape)
    pixels, depths = frustum_pixels_and_depths(cfg, cfg.frustum_stride)
    assert len(pixels) == bins * (32 // cfg.frustum_stride) * (48 // cfg.frustum_stride)
    chosen = np.isclose(depths.numpy(), cfg.depth_bins[0] + (k + 0.5) * cfg.depth_bins[2])
    for camera in range(2):
        rays = np.linalg.inv(intrinsics[camera].numpy()) @ np.c_[pixels.numpy(), np.ones(len(pixels))].T
        points = geo.transform_points(lidar_from_camera[camera].numpy(), (rays * depths.numpy()).T)
        index = grid.point_to_index(points)
        for (i, j, kk), of_bin_k in zip(index[grid.in_range(index)], chosen[grid.in_range(index)]):
            expected[i, j, kk] += of_bin_k
            counts[i, j, kk] += 1
    assert expected.sum() > 0
    if pooling == "mean":
        expected = expected / np.maximum(counts, 1)
    for channel in range(cfg.context_channels):
        np.testing.assert_allclose(volumes[0, channel].detach().numpy(), expected, atol=1e-3)


# --------------------------------------------------------------------------- warp
def _transform(yaw: float, translation) -> torch.Tensor:
    return torch.from_numpy(geo.make_transform(geo.yaw_to_matrix(yaw), translation)).float()[None]


def test_warp_by_integer_voxel_translation_shifts_each_axis():
    grid = geo.VoxelGrid((-1.6, -1.2, -0.4), (1.6, 1.2, 0.4), 0.2)  # 16 x 12 x 4: distinct axes
    volume = torch.randn(1, 2, *grid.shape, generator=torch.Generator().manual_seed(2))
    shift = (2, -3, 1)
    warped = warp_to_present(volume, _transform(0.0, [s * 0.2 for s in shift]), grid)
    expected = torch.zeros_like(volume)
    expected[:, :, 2:, :-3, 1:] = volume[:, :, :-2, 3:, :-1]  # out[i] = volume[i - shift]
    # grid_sample's rounding of the sample coordinates: measured max |error| 4.8-6.2e-6 (seeds 0-2, 1/2 threads,
    # mkldnn on/off, AMD EPYC), 0.62 of the old 1e-5; 5e-5 is a margin of 8, and a voxel off by one errs by ~1
    torch.testing.assert_close(warped, expected, atol=5e-5, rtol=0)


def test_warp_by_quarter_turn_and_translation_permutes_voxels():
    grid = geo.VoxelGrid((-1.6, -1.6, -0.4), (1.6, 1.6, 0.4), 0.2)  # symmetric in x, y: 16 x 16 x 4
    volume = torch.randn(1, 3, *grid.shape, generator=torch.Generator().manual_seed(3))
    warped = warp_to_present(volume, _transform(math.pi / 2, [0.4, 0.0, 0.0]), grid)
    rotated = volume.flip(3).transpose(2, 3)  # out[i, j] = volume[j, n - 1 - i] for +90 deg about z
    expected = torch.zeros_like(volume)
    expected[:, :, 2:] = rotated[:, :, :-2]  # then +2 voxels along x
    # measured max |error| 4.8-5.7e-6 (seeds 0-2, 1/2 threads, mkldnn on/off, AMD EPYC): margin 9 at 5e-5
    torch.testing.assert_close(warped, expected, atol=5e-5, rtol=0)


def test_warp_of_a_linear_field_matches_the_closed_form_transform():
    """Trilinear interpolation reproduces linear fields exactly: inside the source volume the
    warped field must equal f(frame_from_present @ centre)."""
    grid = geo.VoxelGrid((-3.2, -3.2, -0.8), (3.2, 3.2, 0.8), 0.2)  # 32 x 32 x 8
    coefficients = torch.tensor([0.7, -1.3, 2.1])
    centres = voxel_centres(grid)
    volume = (centres @ coefficients + 0.5)[None, None]
    present_from_frame = torch.from_numpy(
        geo.make_transform(geo.quaternion_to_matrix([0.99, 0.02, -0.03, 0.12]), [0.37, -0.52, 0.05])
    ).float()
    warped = warp_to_present(volume, present_from_frame[None], grid)[0, 0]
    source = geo.transform_points(geo.invert_transform(present_from_frame.numpy().astype(np.float64)),
                                  centres.reshape(-1, 3).numpy()).reshape(*grid.shape, 3)
    expected = torch.from_numpy(source).float() @ coefficients + 0.5
    # well inside the source volume (at least one voxel from its faces): no zero padding involved
    coords = (source - np.asarray(grid.lower)) / grid.voxel_size
    inside = np.all((coords > 1.0) & (coords < np.asarray(grid.shape) - 1.0), axis=-1)
    assert inside.sum() > 1000
    torch.testing.assert_close(warped[torch.from_numpy(inside)], expected[torch.from_numpy(inside)], atol=1e-4, rtol=0)
    assert (
        warped[torch.from_numpy(~np.all((coords > -1) & (coords < np.asarray(grid.shape) + 1), axis=-1))].abs().max()
        == 0
    )


def test_warp_identity_is_exact_and_differentiable():
    grid = geo.VoxelGrid((-0.8, -0.8, -0.4), (0.8, 0.8, 0.4), 0.2)
    volume = torch.randn(2, 2, *grid.shape, requires_grad=True)
    warped = warp_to_present(volume, torch.eye(4).expand(2, 4, 4), grid)
    torch.testing.assert_close(warped, volume, atol=1e-5, rtol=0)  # measured 2.2-3.5e-6 (same settings): margin 2.9
    warped.sum().backward()
    assert torch.isfinite(volume.grad).all() and volume.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="do not fit grid"):
        warp_to_present(volume, torch.eye(4).expand(3, 4, 4), grid)


# --------------------------------------------------------------------------- config, presets, weights
@pytest.mark.parametrize("preset", ["paper", "tiny", "efficient"])
def test_presets_load(preset):
    cfg = load_model_config(preset, ["model.num_classes=3"])
    assert cfg.num_classes == 3 and cfg.num_output_frames == 5 and cfg.num_input_frames == 3
    assert len(cfg.cameras) == 6


def test_paper_preset_is_the_papers_configuration():
    cfg = load_model_config("paper")
    assert cfg.image_size == (896, 1600) and cfg.voxel_grid().shape == (128, 128, 10)
    assert cfg.num_depth_bins == 112 and cfg.feature_size == (56, 100)
    assert cfg.num_input_frames * (cfg.context_channels + 6) == 210
    assert tuple(cfg.num_input_frames * c for c in cfg.voxel_channels_per_frame) == (96, 192, 384, 768)
    assert (cfg.loss.occupancy_weight, cfg.loss.flow_weight, cfg.loss.depth_weight) == (0.5, 0.05, 0.5)


def test_bad_config_values_name_the_key():
    with pytest.raises(ConfigError, match="model.image_size"):
        small_config(image_size=(30, 48))
    with pytest.raises(ConfigError, match="model.voxel_factor"):
        small_config(voxel_factor=3)
    with pytest.raises(ConfigError, match="model.depth_bins"):
        small_config(depth_bins=(5.0, 1.0, 1.0))
    with pytest.raises(ConfigError, match="model.lift_stride"):
        small_config(lift_stride=3)
    with pytest.raises(ConfigError, match="model.voxel_pooling"):
        small_config(voxel_pooling="max")
    with pytest.raises(ConfigError, match="unknown config key"):
        load_model_config("tiny", ["model.no_such_key=1"])


def test_pretrained_weights_load_from_a_local_file(tmp_path):
    import torchvision

    source = torchvision.models.mobilenet_v3_small()
    path = tmp_path / "mobilenet.pth"
    torch.save(source.state_dict(), path)
    encoder = TrunkFPNEncoder("mobilenet_v3_small", 8, 8, pretrained_path=str(path))
    torch.testing.assert_close(encoder.trunk.features[0][0].weight, source.features[0][0].weight)
    with pytest.raises(PretrainedWeightsError, match="no such file"):
        TrunkFPNEncoder("mobilenet_v3_small", 8, 8, pretrained_path=str(tmp_path / "missing.pth"))
    torch.save({"conv1.weight": torch.zeros(1)}, tmp_path / "wrong.pth")
    with pytest.raises(PretrainedWeightsError, match="wrong.pth"):
        TrunkFPNEncoder("mobilenet_v3_small", 8, 8, pretrained_path=str(tmp_path / "wrong.pth"))


def test_pretrained_imagenet_reads_the_torch_cache_and_never_downloads_in_tests(tmp_path, monkeypatch):
    from pathlib import Path

    import torchvision

    from cam4docc.engine.config import load_experiment

    def no_download(url, *args, **kwargs):
        raise OSError(f"tests never download ({url})")

    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    monkeypatch.setattr(torch.hub, "download_url_to_file", no_download)
    weights = torchvision.models.MobileNet_V3_Small_Weights.IMAGENET1K_V1
    with pytest.raises(PretrainedWeightsError, match="pretrained=imagenet: cannot fetch .*pretrained_path"):
        TrunkFPNEncoder("mobilenet_v3_small", 8, 8, pretrained="imagenet")
    source = torchvision.models.mobilenet_v3_small()  # stands in for the ImageNet file in the cache
    cached = tmp_path / "hub" / "checkpoints" / Path(weights.url).name
    cached.parent.mkdir(parents=True, exist_ok=True)  # torch.hub made it on the failed try
    torch.save(source.state_dict(), cached)
    encoder = TrunkFPNEncoder("mobilenet_v3_small", 8, 8, pretrained="imagenet")
    torch.testing.assert_close(encoder.trunk.features[0][0].weight, source.features[0][0].weight)
    assert load_experiment("paper").model.pretrained == "imagenet" and load_model_config("paper").pretrained is None
    assert load_experiment("efficient").model.pretrained == "imagenet"
    with pytest.raises(ConfigError, match="model.pretrained"):
        load_model_config("tiny", ["model.pretrained=imagenet21k"])


def test_ocfnet_under_bfloat16_autocast_keeps_geometry_in_float32():
    cfg = small_config()
    model = build_model(cfg)
    batch = random_batch(cfg)
    # oneDNN's CPU bf16 kernels: 2 in 10 runs of this test after the lifting / warp tests wrote
    # non-finite values in the 3D encoder's 4 x 4 x 1 stage (never with oneDNN off); what this
    # test checks is our dtype handling, so it runs torch's native kernels
    with torch.backends.mkldnn.flags(enabled=False), torch.autocast("cpu", dtype=torch.bfloat16):
        outputs = model(batch)
        volumes, _ = model.lifting(model.image_encoder(batch["images"].flatten(0, 2)),
                                   batch["intrinsics"].flatten(0, 2), batch["lidar_from_camera"].flatten(0, 2), 3)
    assert volumes.dtype == torch.float32
    assert all(torch.isfinite(v.float()).all() for v in outputs.values())
    assert outputs["occupancy_logits"].shape == (1, 5, 2, 16, 16, 4)


def test_weights_of_another_trunk_fail_with_the_file_name(tmp_path):
    import torchvision

    path = tmp_path / "resnet18.pth"
    torch.save(torchvision.models.resnet18().state_dict(), path)
    with pytest.raises(PretrainedWeightsError, match="resnet18.pth.*does not fit"):
        TrunkFPNEncoder("resnet34", 8, 8, pretrained_path=str(path))


def test_model_config_round_trips_through_saved_yaml(tmp_path):
    from cam4docc.config import load_section, save_config

    cfg = load_model_config("efficient", ["model.num_classes=3", "model.loss.depth_loss=ce"])
    save_config({"model": cfg}, tmp_path / "config.yaml")
    assert load_section(ModelConfig, tmp_path / "config.yaml", "model") == cfg


def test_occupancy_prior_sets_the_initial_class_probabilities():
    cfg = small_config(occupancy_prior=(0.9, 0.06, 0.04), num_classes=2)
    model = build_model(cfg)
    probabilities = model.occupancy_head.out.bias.detach().softmax(0)
    torch.testing.assert_close(probabilities, torch.tensor([0.9, 0.06]) / 0.96)
    with pytest.raises(ConfigError, match="occupancy_prior"):
        small_config(occupancy_prior=(1.0,))
