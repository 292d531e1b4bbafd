"""``cam4docc build --source lyft`` on a synthetic world in the Lyft layout (task 1 only)."""

import pytest

from cam4docc import io
from cam4docc.builder.config import BuildConfig
from cam4docc.builder.runner import BuildError, run_build
from cam4docc.sources import Source, SourceError, UnknownSourceError, open_source


def test_lyft_world_builds_task1(tmp_path):
    from cam4docc.synthetic.lyft import generate_lyft

    info = generate_lyft(tmp_path / "lyft", "mini", seed=0, num_scenes=1, frames_per_scene=7, image_size=(45, 80),
                         progress=False)
    version = next(p.name for p in (tmp_path / "lyft").iterdir() if (p / "scene.json").is_file())
    source = open_source("lyft", info.dataroot, version)
    assert isinstance(source, Source) and not source.has_occupancy and source.resolved_options()["visibility"]
    assert {scene.name for scene in source.scenes()} == {name for names in source.splits.values() for name in names}
    with pytest.raises(BuildError, match="preset=reference .* lyft names them otherwise"):  # (it would find no GMO)
        run_build(source, tmp_path / "ref", BuildConfig(preset="reference"), progress=False)
    summary = run_build(source, tmp_path / "out", BuildConfig(), progress=False)
    index = io.read_index(tmp_path / "out")
    assert (index.source, index.has_fine, index.frame_interval) == ("lyft", False, pytest.approx(0.2))
    assert summary["sequences_written"] == 1 and summary["instances"] > 0
    sequence_id = io.list_sequences(tmp_path / "out")[0]
    assert (io.read_labels(tmp_path / "out", sequence_id, 1) == io.GMO).sum() > 0
    with pytest.raises(io.LabelFormatError, match="fine-grained"):
        io.read_labels(tmp_path / "out", sequence_id, 2)
    with pytest.raises(SourceError, match="occupancy"):
        open_source("lyft", info.dataroot, version, occ_root=tmp_path)
    with pytest.raises(UnknownSourceError, match="unknown source"):
        open_source("waymo", info.dataroot, version)
