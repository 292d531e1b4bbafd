"""``build.gmo_classes=eight`` (the reference's V1.2 classes): every GMO voxel carries its category,
1..8 in the paper's order, GSO is 9, and the union of the eight classes is exactly the one-class GMO."""

import numpy as np
import pytest
from test_build_labels import GRID, box, build, config, scene

from cam4docc import io
from cam4docc.builder.assemble import OCC_CLASS_NAMES
from cam4docc.builder.classes import gmo_class
from cam4docc.builder.config import BuildConfig
from cam4docc.builder.reference_mode import reference_category
from cam4docc.builder.runner import run_build
from cam4docc.config import ConfigError
from cam4docc.data.config import DataConfig, DataError
from cam4docc.data.dataset import InputSpec, OccupancyDataset
from cam4docc.data.targets import block_counts, downsample_labels
from cam4docc.engine.config import load_experiment
from cam4docc.geometry import VoxelGrid
from cam4docc.io.fine import frame_path, write_frame
from cam4docc.io.sparse import SparseFrames
from cam4docc.sources import open_source
from cam4docc.sources.nuscenes import NuScenesSource
from cam4docc.tasks import EIGHT_GSO, GMO_CATEGORIES, LABEL_CLASSES, TASKS, category_id, get_task, gmo_classes_of

#: one box of each category (the ninth an emergency vehicle: a car with ``include_emergency``), at
#: voxel centres 2 m apart on the 40 x 40 x 10 grid of test_build_labels, with its OpenOccupancy class
BOXES = [("vehicle.bicycle", 2), ("vehicle.bus.bendy", 3), ("vehicle.car", 4), ("vehicle.construction", 5),
         ("vehicle.motorcycle", 6), ("vehicle.trailer", 9), ("vehicle.truck", 10), ("human.pedestrian.adult", 7),
         ("vehicle.emergency.police", 4)]
CENTRES = [(i, j, 5) for i in (9, 19, 29) for j in (9, 19, 29)]


def test_the_class_table_names_eight_categories_then_gso():
    assert LABEL_CLASSES["eight"] == {1: "bicycle", 2: "bus", 3: "car", 4: "construction_vehicle", 5: "motorcycle",
                                      6: "trailer", 7: "truck", 8: "pedestrian", 9: "GSO"}
    assert [get_task(t, "eight").num_classes for t in TASKS] == [9, 9, 10, 10]
    assert get_task(3, "eight").gso == EIGHT_GSO and get_task(3, "eight").gmo_class_ids == tuple(range(1, 9))
    assert [get_task(t, "eight").gmo_only for t in TASKS] == [True, True, False, False]
    assert get_task(4, "eight").class_names[-1] == "GSO" and get_task(4).class_names == ("GMO", "GSO")
    assert category_id("pedestrian") == 8 and gmo_classes_of({}) == "one"
    with pytest.raises(ValueError, match="one of the eight"):
        category_id("animal")
    with pytest.raises(ValueError, match="gmo_classes must be one of"):
        get_task(1, "nine")
    with pytest.raises(ValueError, match="gmo_classes must be one of"):
        BuildConfig(gmo_classes="nine")
    assert "gmo_classes" not in BuildConfig().label_options()  # (a one-class root's index as before the option)
    assert BuildConfig(gmo_classes="eight").label_options()["gmo_classes"] == "eight"


def test_the_reference_v12_categories_by_its_name_parts():
    expected = {"vehicle.bicycle": "bicycle", "vehicle.bus.bendy": "bus", "vehicle.car": "car",
                "vehicle.construction": "construction_vehicle", "human.pedestrian.construction_worker":
                "construction_vehicle", "human.pedestrian.adult": "pedestrian", "vehicle.trailer": "trailer",
                "vehicle.emergency.police": None, "vehicle.emergency.ambulance": None,
                "static_object.bicycle_rack": None, "animal": None}
    assert {name: reference_category(name) for name in expected} == expected


def _occupancy_files(tmp_path):
    """Per key frame: each box's centre voxel of its class, a pedestrian voxel in the car box, a road
    voxel under the bicycle, a bus voxel of no box and a noise voxel."""
    (i, j, _), car = CENTRES[0], CENTRES[2]
    rows = [(*c, cls) for c, (_, cls) in zip(CENTRES, BOXES)]
    rows += [(car[0], car[1] + 1, car[2], 7), (i, j, 0, 11), (35, 35, 5, 3), (2, 30, 2, 0)]
    paths = []
    for frame in range(7):
        array = np.array([[z, y, x, cls] for x, y, z, cls in rows], np.int64)
        paths.append(str(tmp_path / f"occ{frame}.npy"))
        np.save(paths[-1], array)
    return paths


def _write_root(root, built, cfg):
    io.write_index(root, io.DatasetIndex(grid=GRID, num_past=2, num_future=4, source="test", version="v",
                                         dataroot=".", has_fine=True, frame_interval=0.5,
                                         options=cfg.label_options()))
    for name, frame in built.frames.items():
        write_frame(frame_path(root, built.meta.split, name), frame)
    io.write_sequence(root, built.meta, built.gmo, built.centres, built.fine)
    return built.meta.sequence_id


def assert_union_is_the_one_class_labels(eight, one):
    """Eight-class labels (ids 1..8, 9) against one-class ones (1, 2) of the same voxels, any shape."""
    np.testing.assert_array_equal((eight >= 1) & (eight <= 8), one == io.GMO)
    np.testing.assert_array_equal(eight == EIGHT_GSO, one == io.GSO)
    np.testing.assert_array_equal(eight == io.IGNORE, one == io.IGNORE)
    np.testing.assert_array_equal(eight == io.FREE, one == io.FREE)


def build_one_and_eight_class_roots(tmp_path):
    """A static box of each category (and its fine voxels) built with one and with eight GMO
    classes: {"one" | "eight": (root, sequence_id)}."""
    frames = [[box(f"b{n}", GRID.flat_to_centre(GRID.flatten(np.array([c])))[0], category=category)
               for n, (c, (category, _)) in enumerate(zip(CENTRES, BOXES))] for _ in range(7)]
    record = scene(frames, occupancy=_occupancy_files(tmp_path))
    roots = {}
    for mode in ("one", "eight"):
        cfg = config(gmo_classes=mode)
        roots[mode] = (tmp_path / mode, _write_root(tmp_path / mode, build(record, 2, cfg, with_fine=True), cfg))
    return roots


def test_each_box_carries_its_category_and_fine_voxels_their_class(tmp_path):
    roots = build_one_and_eight_class_roots(tmp_path)
    (root, sequence_id), (one_root, _) = roots["eight"], roots["one"]
    meta = io.read_meta(root, sequence_id)
    assert [i.gmo_class for i in sorted(meta.instances, key=lambda i: i.instance_token)] == [
        "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "trailer", "truck", "pedestrian", "car"]
    car = CENTRES[2]
    for task in TASKS:
        eight, one = io.read_labels(root, sequence_id, task, "eight"), io.read_labels(one_root, sequence_id, task)
        assert_union_is_the_one_class_labels(eight, one)
        np.testing.assert_array_equal(io.read_labels(root, sequence_id, task), one)  # its one-class view
        for centre, (category, cls) in zip(CENTRES, BOXES):
            expected = category_id(gmo_class(category)) if task in (1, 3) else category_id(OCC_CLASS_NAMES[cls])
            assert (eight[:, centre[0], centre[1], centre[2]] == expected).all(), (task, category)
        # the pedestrian voxel in the car box: the car's in the boxes, a pedestrian in the fine labels
        assert (eight[:, car[0], car[1] + 1, car[2]] == (3 if task in (1, 3) else 8)).all()
        if task in (1, 3):  # every voxel of a box has its category
            labels, instances = io.SequenceLabels(root, sequence_id), io.read_instances(root, sequence_id, 1)
            of_instance = {i.id: category_id(i.gmo_class) for i in meta.instances}
            gmo = instances > 0
            np.testing.assert_array_equal(eight[gmo], np.vectorize(of_instance.get)(instances[gmo]))
            assert labels.gmo.values["category"].dtype == np.uint8
        if task in (3, 4):
            assert (eight[:, CENTRES[0][0], CENTRES[0][1], 0] == EIGHT_GSO).all()
        assert (eight[:, 35, 35, 5] == (io.FREE if task == 1 else io.IGNORE)).all()  # a bus voxel of no box
    unordered = io.labels.read_fine_task_labels(root, sequence_id, 4, gmo_classes="eight").sorted()
    np.testing.assert_array_equal(unordered.to_dense("label", np.uint8, io.FREE), io.read_labels(root, sequence_id, 4,
                                                                                                 "eight"))
    with pytest.raises(io.LabelFormatError, match="build.gmo_classes=eight"):
        io.read_labels(one_root, sequence_id, 1, "eight")
    with pytest.raises(io.LabelFormatError, match="build.gmo_classes=eight"):
        io.labels.read_fine_task_labels(one_root, sequence_id, 2, gmo_classes="eight")


@pytest.fixture(scope="module")
def mini_roots(mini_world, tmp_path_factory):
    """The mini world built with nuScenes-Occupancy as one and as eight GMO classes: {mode: (root, summary)}."""
    source = NuScenesSource(mini_world.dataroot, mini_world.version, mini_world.occupancy_root)
    out = tmp_path_factory.mktemp("eight_classes")
    return {mode: (out / mode, run_build(source, out / mode, BuildConfig(gmo_classes=mode), progress=False))
            for mode in ("one", "eight")}


def test_synthetic_world_eight_classes_union_and_categories(mini_roots):
    (root, summary), (one_root, one_summary) = mini_roots["eight"], mini_roots["one"]
    assert io.read_index(root).options["gmo_classes"] == "eight" and "gmo_classes" not in io.read_index(
        one_root).options
    voxels = summary["voxels"]
    assert sum(voxels[f"gmo_{name}"] for name in GMO_CATEGORIES if f"gmo_{name}" in voxels) == voxels["gmo_inflated"]
    assert summary["instances_per_class"] == one_summary["instances_per_class"]
    seen = {1: set(), 2: set()}
    for sequence_id in io.list_sequences(root):
        labels, meta = io.SequenceLabels(root, sequence_id), io.read_meta(root, sequence_id)
        for task in TASKS:
            eight = labels.sparse_labels(task, "eight")
            one = io.SequenceLabels(one_root, sequence_id).sparse_labels(task)
            np.testing.assert_array_equal(eight.index, one.index)
            np.testing.assert_array_equal(eight.offsets, one.offsets)
            assert_union_is_the_one_class_labels(eight.values["label"], one.values["label"])
        # inflated: every voxel its instance's category; fine: every GMO voxel its own class's
        of_instance = {i.id: category_id(i.gmo_class) for i in meta.instances}
        expected = np.array([of_instance[i] for i in labels.gmo.values["instance"].tolist()], np.uint8)
        np.testing.assert_array_equal(labels.sparse_labels(1, "eight").values["label"], expected)
        fine, fine_labels = labels.fine, labels.sparse_labels(4, "eight").values["label"]
        assigned = fine.values["instance"] > 0
        expected = [category_id(OCC_CLASS_NAMES[c]) for c in fine.values["cls"][assigned].tolist()]
        np.testing.assert_array_equal(fine_labels[assigned], expected)
        seen[1] |= set(expected_task1 := labels.sparse_labels(1, "eight").values["label"].tolist())
        seen[2] |= set(expected)
        assert set(expected_task1) == {of_instance[i] for i in set(labels.gmo.values["instance"].tolist())}
    # every category the world's valid instances have appears (the mini world's windows have no valid trailer)
    drawn = {category_id(name) for name in summary["instances_per_class"]}
    assert seen[1] == drawn and len(seen[1]) >= 7 and len(seen[2]) >= 6


def test_lyft_world_eight_classes(tmp_path):
    from cam4docc.synthetic.lyft import generate_lyft

    info = generate_lyft(tmp_path / "lyft", "mini", seed=0, num_scenes=1, frames_per_scene=7, image_size=(45, 80),
                         progress=False)
    version = next(p.name for p in (tmp_path / "lyft").iterdir() if (p / "scene.json").is_file())
    source = open_source("lyft", info.dataroot, version)
    for mode in ("one", "eight"):
        run_build(source, tmp_path / mode, BuildConfig(gmo_classes=mode), progress=False)
    sequence_id = io.list_sequences(tmp_path / "eight")[0]
    eight = io.read_labels(tmp_path / "eight", sequence_id, 1, "eight")
    assert_union_is_the_one_class_labels(eight, io.read_labels(tmp_path / "one", sequence_id, 1))
    meta, instances = io.read_meta(tmp_path / "eight", sequence_id), io.read_instances(tmp_path / "eight", sequence_id)
    of_instance = {i.id: category_id(gmo_class(i.category)) for i in meta.instances}
    gmo = instances > 0
    np.testing.assert_array_equal(eight[gmo], np.vectorize(of_instance.get)(instances[gmo]))
    assert len(set(np.unique(eight[gmo]).tolist())) >= 3


def test_reference_preset_eight_classes_on_the_synthetic_world(mini_world, tmp_path):
    """The reference's V1.2 rules: its categories (a construction worker is a construction vehicle),
    and with no emergency vehicle in the world, the union is exactly its V1.1 GMO."""
    source = NuScenesSource(mini_world.dataroot, mini_world.version)
    for mode in ("one", "eight"):
        run_build(source, tmp_path / mode, BuildConfig(preset="reference", gmo_classes=mode), progress=False)
    for sequence_id in io.list_sequences(tmp_path / "eight"):
        labels, meta = io.SequenceLabels(tmp_path / "eight", sequence_id), io.read_meta(tmp_path / "eight", sequence_id)
        one = io.SequenceLabels(tmp_path / "one", sequence_id)
        eight = labels.sparse_labels(1, "eight")
        np.testing.assert_array_equal(eight.index, one.gmo.index)
        np.testing.assert_array_equal(eight.offsets, one.gmo.offsets)
        np.testing.assert_array_equal(labels.gmo.values["instance"], one.gmo.values["instance"])
        of_instance = {i.id: category_id(reference_category(i.category)) for i in meta.instances}
        assert all(i.gmo_class == reference_category(i.category) for i in meta.instances)
        np.testing.assert_array_equal(eight.values["label"], [of_instance[i] for i in labels.gmo.values["instance"]])


# --------------------------------------------------------------------------- training targets and classes
WEIGHTS_10 = "model.loss.class_weights=[1, 5, 5, 5, 5, 5, 5, 5, 5, 1]"


def test_the_model_predicts_nine_or_ten_classes_with_eight_gmo_classes():
    assert [load_experiment(None, [f"task={t}", "data.gmo_classes=eight", WEIGHTS_10]).model.num_classes
            for t in TASKS] == [9, 9, 10, 10]
    assert load_experiment("ocfnet-v1.2").model.num_classes == 9  # (its preset reads the eight categories)
    assert load_experiment("ocfnet-v1.1").model.num_classes == 2
    with pytest.raises(ConfigError, match="follows the task and data.gmo_classes"):
        load_experiment(None, ["data.gmo_classes=eight", "model.num_classes=2"])


@pytest.mark.parametrize("task", TASKS)
def test_one_class_weights_and_prior_spread_over_the_eight_categories(task):
    """Every preset writes class weights and prior per kind (free, GMO, GSO); with eight GMO
    classes each category takes GMO's weight and an eighth of its frequency."""
    for preset in ("tiny", "baselines/static_world", "baselines/bev_ocfnet", "baselines/spc"):
        one = load_experiment(preset, [f"task={task}"]).model
        eight = load_experiment(preset, [f"task={task}", "data.gmo_classes=eight"]).model
        kinds = get_task(task, "eight").kinds
        assert eight.num_classes == len(kinds) and list(eight.loss.class_weights) == [
            one.loss.class_weights[k] for k in kinds]
        if one.occupancy_prior is not None:
            prior = [one.occupancy_prior[k] / (8 if k == io.GMO else 1) for k in kinds]
            assert list(eight.occupancy_prior) == pytest.approx(prior)
            assert sum(eight.occupancy_prior) == pytest.approx(sum(one.occupancy_prior[:one.num_classes]))
    # a list with an entry per class is the user's: kept as given
    given = load_experiment(None, [f"task={task}", "data.gmo_classes=eight", WEIGHTS_10]).model.loss.class_weights
    assert list(given) == [1, 5, 5, 5, 5, 5, 5, 5, 5, 1]


def test_block_labels_count_every_category():
    grid = VoxelGrid((0.0, 0.0, 0.0), (0.8, 0.4, 0.4), 0.2)  # 4 x 2 x 2 voxels: blocks x 0..1 and x 2..3
    dense = np.zeros(grid.shape, np.uint8)
    dense[0], dense[1] = [[3, 3], [3, 2]], [[3, 9], [255, 0]]  # car 4, bus, GSO, ignore, free
    dense[2], dense[3] = [[8, 8], [1, 1]], [[9, 9], [9, 255]]  # GSO 3, pedestrian 2, bicycle 2, ignore
    flat = np.flatnonzero(dense)
    label = dense.reshape(-1)[flat]
    classes = tuple(LABEL_CLASSES["eight"])
    counts = block_counts(grid, flat, label, 2, classes)
    assert counts.shape == (2, 11) and counts[0].tolist() == [1, 0, 1, 4, 0, 0, 0, 0, 0, 1, 1]
    frames = SparseFrames.from_frames(grid.shape, [(flat, {"label": label})])
    assert downsample_labels(frames, grid, 2, "occupied", classes).reshape(-1).tolist() == [3, 9]
    # majority: car leads by 3 > 1 ignored voxel; GSO leads the pedestrians by 1, not more than 1 ignored
    assert downsample_labels(frames, grid, 2, "majority", classes).reshape(-1).tolist() == [3, 255]
    with pytest.raises(ValueError, match="unknown class ids"):
        block_counts(grid, flat, label, 2)  # (one-class codes)


def test_training_targets_of_an_eight_class_root(mini_roots):
    spec = InputSpec(image_size=(16, 32), cameras=("CAM_FRONT",), num_past=2, num_future=4, voxel_factor=4)
    config = DataConfig(augment=False, depth_targets=False, gmo_classes="eight")
    root, one_root = mini_roots["eight"][0], mini_roots["one"][0]
    for task in (1, 3):
        eight = OccupancyDataset(root, "train", task, spec, config)[0]
        one = OccupancyDataset(root, "train", task, spec, DataConfig(augment=False, depth_targets=False))[0]
        labels = eight["labels"].numpy()
        assert set(np.unique(labels).tolist()) <= set(range(10)) | {255} and len(np.unique(labels)) > 3
        np.testing.assert_array_equal(eight["flow_mask"].numpy(), (labels >= 1) & (labels <= 8))
        np.testing.assert_array_equal(eight["flow"].numpy(), one["flow"].numpy())
        assert ((one["labels"].numpy() == io.GMO) <= (labels >= 1)).all()  # (blocks may change hands, not vanish)
    with pytest.raises(DataError, match="build.gmo_classes=eight"):
        OccupancyDataset(one_root, "train", 1, spec, config)
