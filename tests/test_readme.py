"""The README's Python example runs as written (paths pointed at a small built world)."""

import re
from pathlib import Path

from cam4docc import io

README = Path(__file__).resolve().parent.parent / "README.md"


def test_readme_python_example_runs(mini_world, tmp_path, monkeypatch):
    from cam4docc.builder.config import BuildConfig
    from cam4docc.builder.runner import run_build
    from cam4docc.config import GridConfig
    from cam4docc.sources.nuscenes import NuScenesSource

    built = tmp_path / "built"
    grid = GridConfig((-12.8, -12.8, -5.0), (12.8, 12.8, 3.0), 0.2)
    run_build(NuScenesSource(mini_world.dataroot, mini_world.version, mini_world.occupancy_root), built,
              BuildConfig(grid=grid), workers=1, progress=False)
    (code,) = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    monkeypatch.chdir(tmp_path)
    exec(compile(code.replace('"/data/cam4docc"', repr(str(built))), "README.md", "exec"), {})
    written = sorted(p.stem for p in (tmp_path / "preds" / "static").glob("*.npz"))
    assert written == io.list_sequences(built, "val") and written
