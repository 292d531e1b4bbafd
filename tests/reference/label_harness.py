"""The reference's label code (github haomo-ai/Cam4DOcc) in its V1.2 mode, through the reference harness.

The harness (``CAM4DOCC_REF_HARNESS``: the folder of ``reference.py``, ``ref_labels.py``, outside this
repository) loads the reference's ``Cam4DOccDataset`` and ``LoadInstanceWithFlow`` from a bare git
mirror and runs them in memory; its dataset is the V1.1 one (``classes = ['vehicle', 'human']``,
``use_separate_classes = False``). ``run_v12`` sets what the reference's own V1.2 config sets instead,
read from that config in the mirror (``class_names``, ``use_separate_classes``), and gives the loader
``use_separate_classes=True`` (it then caches under ``MMO/``, which must exist). Everything else is
the harness's: the dataset's records, sequence rows and the stored format of its labels
(``reference.write_ref_labels``: ``seg{k}``, ``segval{k}`` (the semantic ids 1..8), ``inst{k}``).

The mirror: ``CAM4DOCC_REF_MIRROR``, or ``CAM4DOCC_MIRRORS/haomo-ai+Cam4DOcc/repo``.
"""

from __future__ import annotations

import ast
import importlib.util
import os
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

CONFIG_V12 = "projects/configs/baselines/OCFNet_in_Cam4DOcc_V1.2.py"


def locate() -> tuple[str, Path] | str:
    """(mirror, harness folder), or why the comparison cannot run."""
    harness = os.environ.get("CAM4DOCC_REF_HARNESS")
    mirror = os.environ.get("CAM4DOCC_REF_MIRROR")
    if not mirror and os.environ.get("CAM4DOCC_MIRRORS"):
        mirror = str(Path(os.environ["CAM4DOCC_MIRRORS"]) / "haomo-ai+Cam4DOcc" / "repo")
    if not harness or not mirror:
        return ("set CAM4DOCC_REF_HARNESS (the reference harness folder) and CAM4DOCC_REF_MIRROR (bare git mirror "
                "of haomo-ai/Cam4DOcc) or CAM4DOCC_MIRRORS (<owner>+<name>/repo mirrors) to compare with the "
                "reference's own label code")
    if not (Path(harness) / "reference.py").is_file():
        return f"CAM4DOCC_REF_HARNESS={harness}: no reference.py there"
    if not Path(mirror).is_dir():
        return f"{mirror}: no mirror of haomo-ai/Cam4DOcc there"
    return mirror, Path(harness)


def _harness_module(harness: Path):
    """The harness's ``reference.py``, as the module ``ref_harness_reference`` (the name ``reference``
    is this folder's package)."""
    name = "ref_harness_reference"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, harness / "reference.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        sys.modules[name] = module
    return sys.modules[name]


def v12_settings(mirror: str) -> dict:
    """``class_names`` and ``use_separate_classes`` as the reference's V1.2 config assigns them."""
    source = subprocess.run(["git", f"--git-dir={mirror}", "show", f"HEAD:{CONFIG_V12}"], capture_output=True,
                            text=True, check=True).stdout
    wanted = {"class_names", "use_separate_classes"}
    settings = {node.targets[0].id: ast.literal_eval(node.value) for node in ast.parse(source).body
                if isinstance(node, ast.Assign) and len(node.targets) == 1
                and isinstance(node.targets[0], ast.Name) and node.targets[0].id in wanted}
    if set(settings) != wanted:
        raise RuntimeError(f"{mirror}: {CONFIG_V12} assigns {sorted(settings)}, not {sorted(wanted)}")
    return settings


def run_v12(mirror: str, harness: Path, dataroot, version: str, sequences: list[str], out: Path) -> dict[str, float]:
    """The reference's V1.2 labels of ``sequences`` (ids ``<scene>_<present index>``) of the nuScenes
    ``dataroot``, stored in ``out`` by ``reference.write_ref_labels`` (those stored already are
    kept: 30-90 s a sequence on 2 cores). Returns the seconds of each sequence run."""
    from nuscenes import NuScenes

    reference = _harness_module(harness)
    ref = reference.load_reference(mirror)
    settings = v12_settings(mirror)
    out.mkdir(parents=True, exist_ok=True)
    todo = [s for s in sequences if s not in set(reference.list_ref_sequences(out))]
    if not todo:
        return {}
    ds = reference.make_dataset(ref, NuScenes(version, dataroot=str(dataroot), verbose=False))
    ds.classes, ds.use_separate_classes = list(settings["class_names"]), settings["use_separate_classes"]
    rows = reference.sequence_rows(ds)
    seconds = {}
    for sequence_id in todo:
        start = time.perf_counter()
        with tempfile.TemporaryDirectory() as cache, warnings.catch_warnings():
            warnings.filterwarnings("ignore", "torch.meshgrid")  # the reference's call, harmless
            os.makedirs(os.path.join(cache, "MMO"))
            ds.pipeline = ref.LoadInstanceWithFlow(cache, grid_size=list(reference.GRID_SHAPE),
                                                   pc_range=list(reference.PC_RANGE),
                                                   use_separate_classes=settings["use_separate_classes"])
            ds.egopose_list, ds.ego2lidar_list, ds.visible_instance_set, ds.instance_dict = [], [], set(), {}
            result = ds.prepare_sequential_data(rows[sequence_id])
        seconds[sequence_id] = time.perf_counter() - start
        reference.write_ref_labels(out, sequence_id, result, reference_commit=ref.commit, dataroot=str(dataroot),
                                   version=version, seconds=seconds[sequence_id], config=CONFIG_V12, **settings)
    return seconds
