"""The package as a user installs it: a wheel built from this checkout, installed into a fresh
virtual environment and run from outside the checkout, finds every preset it ships.

The fresh environment borrows this one's dependencies (a ``.pth`` line to its site-packages) so
nothing is downloaded; cam4docc itself comes only from the wheel."""

import shutil
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

CHECK = """
import pathlib, sys
import cam4docc
from cam4docc.cli import main
from cam4docc.config import load_section, preset_names, PRESET_DIR
from cam4docc.engine.config import load_experiment
from cam4docc.models import ModelConfig

here = pathlib.Path(cam4docc.__file__).resolve()
assert pathlib.Path(sys.prefix).resolve() in here.parents, f"cam4docc from {here}, not the wheel"
names = preset_names()
assert {"tiny", "paper", "efficient", "powerbev_tiny", "bev_ocfnet", "spc", "static_world"} <= set(names), names
for name in names:
    load_experiment(name)
for path in sorted((PRESET_DIR / "models").glob("*.yaml")):
    load_section(ModelConfig, path, "model")
assert main(["profile", "--config", "tiny", "--no-train-step"]) == 0
print("wheel ok:", len(names), "presets")
"""


def test_a_wheel_installed_elsewhere_finds_its_presets(tmp_path):
    source = tmp_path / "source"  # a copy: building writes build/ and egg-info beside the sources
    shutil.copytree(ROOT / "cam4docc", source / "cam4docc", ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, source / name)
    dist = tmp_path / "dist"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(dist),
                    str(source)], check=True, cwd=tmp_path)
    (wheel,) = dist.glob("cam4docc-*.whl")
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=False)
    python = env_dir / "bin" / "python"
    purelib = Path(subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                                  check=True, capture_output=True, text=True).stdout.strip())
    (purelib / "borrowed.pth").write_text(sysconfig.get_path("purelib") + "\n")  # torch & co., after the wheel
    subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "-q", str(wheel)],
                   check=True)
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    done = subprocess.run([str(python), "-c", CHECK], cwd=outside, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "wheel ok" in done.stdout
