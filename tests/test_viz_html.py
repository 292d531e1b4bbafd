"""The HTML viewer: cube merging, the page's payload, the CLI, and the page in headless Chromium.

The browser tests need playwright (the ``test`` extra) and a system Chromium (Debian's
``chromium``, which ``.ci/run`` installs); without them they are skipped, saying which is missing.
"""

import base64
import json
import re
from pathlib import Path

import numpy as np
import pytest
from matplotlib.colors import to_rgb
from PIL import Image

from cam4docc import io
from cam4docc.cli import main
from cam4docc.geometry import VoxelGrid
from cam4docc.io.sparse import SparseFrames
from cam4docc.viz.bev import time_colours
from cam4docc.viz.blocks import merge_frames, surface
from cam4docc.viz.figure import ARROW_COLOUR
from cam4docc.viz.html import (
    PRESENT_COLOUR,
    ViewerConfig,
    _instance_colours,
    sequence_payload,
    write_html,
    write_report,
)
from cam4docc.viz.scene import CAMERA_LAYOUT

GRID = VoxelGrid((-12.8, -12.8, -2.0), (12.8, 12.8, 2.0), 0.2)  # 128 x 128 x 20
NP, NF = 2, 4
SEQ = "scene-0001_0000"
SLAB = (np.zeros(3), (8.0, 8.0, 1.6))  # instance 1: a parked 8 m x 8 m slab at the origin
CAR_SIZE = (1.8, 4.0, 1.6)  # instance 2: a car driving along y at x = -9 m, 2 m per frame


def car_centre(t: int) -> np.ndarray:
    return np.array([-9.0, -8.0 + 2.0 * t, 0.0])


def write_root(root):
    """A built root of one sequence: the slab, the car, a ground sheet (fine GSO), six JPEGs per key frame."""
    io.write_index(root, io.DatasetIndex(grid=GRID, num_past=NP, num_future=NF, source="test", version="v-html",
                                         dataroot="data", has_fine=True, frame_interval=0.5))
    xs, ys = np.meshgrid(np.arange(128), np.arange(128), indexing="ij")
    ground = GRID.flatten(np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, 2)], -1))
    centres = np.full((NP + NF + 1, 3, 3), np.nan, np.float32)
    gmo_frames, fine_frames = [], []
    for t in range(-NP, NF + 1):
        centres[NP + t, 1], centres[NP + t, 2] = SLAB[0], car_centre(t)
        if t < 0:
            continue
        slab = GRID.voxels_in_box(SLAB[0], SLAB[1], np.eye(3))
        car = GRID.voxels_in_box(car_centre(t), CAR_SIZE, np.eye(3))
        index, first = np.unique(np.concatenate([slab, car]), return_index=True)
        instance = np.concatenate([np.full(len(slab), 1), np.full(len(car), 2)]).astype(np.uint16)[first]
        gmo_frames.append((index, {"instance": instance}))
        static = np.setdiff1d(ground, index)
        fine_frames.append((np.concatenate([index, static]),
                            {"cls": np.concatenate([np.full(len(index), 4), np.full(len(static), 11)]).astype(np.uint8),
                             "instance": np.concatenate([instance, np.zeros(len(static), np.uint16)])}))
    rng = np.random.default_rng(0)
    frames = []
    for t in range(-NP, NF + 1):
        cameras = []
        for channel in [c for row in CAMERA_LAYOUT for c in row]:
            path = f"samples/{channel}/{t + NP}.jpg"
            (root / "data" / "samples" / channel).mkdir(parents=True, exist_ok=True)
            Image.fromarray(rng.integers(0, 255, (36, 64, 3), dtype=np.uint8)).save(root / "data" / path)
            cameras.append(io.CameraMeta(channel, path, 64, 36, np.eye(3).tolist(), np.eye(4).tolist()))
        frames.append(io.FrameMeta(t, f"s{t}", t * 500000, f"l{t}", "x", np.eye(4).tolist(), np.eye(4).tolist(),
                                   cameras))
    instances = [io.InstanceMeta(i, f"inst{i}", "vehicle.car", "car", -NP, NF) for i in (1, 2)]
    io.write_sequence(root, io.SequenceMeta(SEQ, "val", "tok", "scene-0001", frames, instances),
                      SparseFrames.from_frames(GRID.shape, gmo_frames), centres,
                      SparseFrames.from_frames(GRID.shape, fine_frames))


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """(built root, prediction folder): the forecast is the task-1 ground truth with the car held
    at its present position (no flow, no instance ids)."""
    base = tmp_path_factory.mktemp("viewer")
    root, pred = base / "built", base / "pred"
    write_root(root)
    labels = io.read_labels(root, SEQ, 1)
    labels[labels == io.IGNORE] = io.FREE
    held = labels.copy()
    held[1:] = labels[0]
    io.write_prediction(pred, SEQ, held)
    return root, pred


# --------------------------------------------------------------------------- cubes
def test_surface_drops_the_inside_of_a_solid():
    shape = np.array([12, 12, 12])
    cube = np.stack(np.meshgrid(*[np.arange(1, 11)] * 3, indexing="ij"), -1).reshape(-1, 3)
    ids = np.sort(np.ravel_multi_index(tuple(cube.T), tuple(shape)))
    assert surface(ids, shape).sum() == 10**3 - 8**3
    assert surface(np.zeros(0, np.int64), shape).shape == (0,)


def test_merge_frames_meets_the_budget_with_the_smallest_cubes():
    cube = np.stack(np.meshgrid(*[np.arange(0, 10)] * 3, indexing="ij"), -1).reshape(-1, 3)
    frames = [GRID.flatten(cube), np.zeros(0, np.int64), GRID.flatten(cube[:1])]
    whole = merge_frames(frames, GRID, budget=1000)
    assert whole.size == 1 and whole.shown[0].sum() == 488 and not whole.shown[1].any() and whole.shown[2].sum() == 1
    merged = merge_frames(frames, GRID, budget=100, values=[np.arange(len(f)) for f in frames])
    assert merged.size == 2 and merged.shown[0].sum() == 5**3 - 3**3 and not merged.sampled
    assert merged.values is not None and len(merged.values) == len(merged.cubes)
    sampled = merge_frames(frames, GRID, budget=3)
    assert sampled.sampled and sampled.shown.sum(axis=1).max() <= 3


def test_merged_cube_centres_cover_their_voxels():
    flat = GRID.flatten(np.array([[3, 5, 7]]))
    merged = merge_frames([flat], GRID, budget=10)
    np.testing.assert_allclose(merged.centres(GRID), GRID.flat_to_centre(flat))


# --------------------------------------------------------------------------- payload and file
def _decode(cubes, dtype="<u2"):
    return np.frombuffer(base64.b64decode(cubes["cubes"]), dtype).reshape(-1, 3)


def test_payload_holds_layers_iou_colours_and_cameras(built):
    root, pred = built
    payload = sequence_payload(root, SEQ, {"held": pred}, ViewerConfig(task=1))
    gt, held = payload["layers"]
    assert (gt["name"], held["name"]) == ("ground truth", "held")
    assert gt["gso_is_context"] and gt["arrows"] is not None and held["arrows"] is None
    assert held["iou"]["GMO"][0] == pytest.approx(100.0) and held["iou"]["GMO"][NF] < 100.0
    assert payload["colours"]["time"][0] == "#333333" and len(payload["colours"]["time"]) == NF + 1
    assert [c for c, _ in payload["cameras"]] == [c for row in CAMERA_LAYOUT for c in row]
    assert all(uri.startswith("data:image/jpeg;base64,") for _, uri in payload["cameras"])
    cubes = _decode(gt["gmo"])
    assert len(cubes) == gt["gmo"]["count"] and gt["gmo"]["size"] == 1
    car_arrows = [a for a in gt["arrows"][2] if a[0] < -5]
    assert len(car_arrows) == 1 and car_arrows[0][4] - car_arrows[0][1] == pytest.approx(2.0, abs=0.3)


def test_an_empty_forecast_has_no_cubes_and_zero_iou(built, tmp_path):
    root, _ = built
    labels = io.read_labels(root, SEQ, 1)
    io.write_prediction(tmp_path / "empty", SEQ, np.zeros_like(labels))
    payload = sequence_payload(root, SEQ, {"empty": tmp_path / "empty"}, ViewerConfig(task=1, cameras=False))
    empty = payload["layers"][1]
    assert empty["gmo"]["count"] == 0 and empty["gso"]["count"] == 0 and payload["cameras"] == []
    assert empty["iou"]["GMO"] == [0.0] * (NF + 1)
    assert merge_frames([np.zeros(0, np.int64)] * 3, GRID, budget=10).shown.shape == (3, 0)


def test_html_is_self_contained(built, tmp_path):
    root, pred = built
    path = write_html(root, [SEQ], tmp_path / "viewer.html", forecasts={"held": pred})
    text = path.read_text()
    assert not re.search(r"<script[^>]+src=|<link[^>]+href=", text)
    assert "Plotly" in text
    data = json.loads(re.search(r'<script type="application/json" id="cam4docc-data">(.*?)</script>', text, re.S)
                      .group(1).replace("<\\/", "</"))
    assert data["sequences"][0]["id"] == SEQ


def test_a_report_page_holds_the_tables_then_the_viewer_then_the_figures(built, tmp_path):
    root, pred = built
    report = "# Report\n\n| approach | IoU_c |\n|---|--:|\n| held | 100.00 |\n\n## Figures\n\n![f](figures/f.png)\n"
    text = write_report(tmp_path / "report.html", report, root, [(SEQ, 1, {"held": pred})], "Report").read_text()
    table, viewer, figures = text.index("<td>held</td>"), text.index('<div id="viewer">'), text.index("<h2>Figures")
    assert table < viewer < figures and '<img alt="f" src="figures/f.png"' in text


def test_cli_writes_the_viewer(built, tmp_path, capsys):
    root, pred = built
    out = tmp_path / "cli.html"
    assert main(["viz", "--data", str(root), "--pred", str(pred), "--sequence", SEQ, "--html", str(out),
                 "--no-cameras"]) == 0
    assert out.is_file() and str(out) in capsys.readouterr().out


def test_cli_rejects_an_unknown_sequence(built, tmp_path, capsys):
    root, _ = built
    assert main(["viz", "--data", str(root), "--sequence", "nope", "--html", str(tmp_path / "x.html")]) != 0
    assert "nope" in capsys.readouterr().err
    assert not (tmp_path / "x.html").exists()


def test_the_documented_python_example_runs(built, tmp_path, monkeypatch):
    root, pred = built
    (code,) = re.findall(r"```python\n(.*?)```", (Path(__file__).parents[1] / "docs" / "viz.md").read_text(), re.S)
    monkeypatch.chdir(tmp_path)
    exec(compile(code.replace('"built"', repr(str(root))).replace('"pred"', repr(str(pred)))
                 .replace('"scene-0002_0002"', repr(SEQ)), "docs/viz.md", "exec"), {})
    assert (tmp_path / "viewer.html").stat().st_size > 10**6


# --------------------------------------------------------------------------- in the browser
def _browser():
    pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install -e '.[test]')")
    from cam4docc.viz import browser

    if browser.find_chromium() is None:
        pytest.skip("no Chromium on this machine (apt-get install chromium, or set CAM4DOCC_CHROMIUM)")
    return browser


def _scene_centre(pixels: np.ndarray, scene: int, scenes: int) -> np.ndarray:
    """RGB median of a 9 x 9 patch at the centre of 3D view ``scene`` of ``#plot`` (30 px title margin)."""
    height, width = pixels.shape[:2]
    row, column = 30 + (height - 30) // 2, int(width * (scene + 0.5) / scenes)
    return np.median(pixels[row - 4:row + 5, column - 4:column + 5].reshape(-1, 3), axis=0)


def _colour(rgb) -> np.ndarray:
    return np.round(np.asarray(rgb, float)[:3] * 255)


def _pixels_near(pixels: np.ndarray, rgb: np.ndarray, tolerance: int = 40) -> int:
    """How many pixels of an H x W x 3 image are within ``tolerance`` (sum of |differences|) of ``rgb``."""
    return int((np.abs(pixels.astype(int) - rgb).sum(axis=2) < tolerance).sum())


def test_viewer_in_chromium(built, tmp_path):
    browser = _browser()
    root, pred = built
    path = write_html(root, [SEQ], tmp_path / "viewer.html", forecasts={"held": pred})
    with browser.open_viewer(path, width=1000, height=800) as (page, errors):
        first = browser.screenshot(page, "#plot")
        assert (np.abs(first.astype(int) - 255).sum(axis=2) > 30).mean() > 0.05, "the 3D view is blank"
        np.testing.assert_allclose(_scene_centre(first, 0, 2), _colour(PRESENT_COLOUR), atol=12,
                                   err_msg="t=0: the slab's colour")
        browser.click(page, "#view")  # top view: the slab covers the centre of both 3D views
        present = browser.screenshot(page, "#plot")
        browser.set_frame(page, 2)
        pixels = browser.screenshot(page, "#plot")
        assert (np.abs(pixels.astype(int) - present).sum(axis=2) > 30).sum() > 200, \
            "moving the slider did not change the picture"
        for scene in (0, 1):
            np.testing.assert_allclose(_scene_centre(pixels, scene, 2), _colour(time_colours(NF)[1]), atol=12,
                                       err_msg=f"t=2, view {scene}: the slab's colour")
        red = _colour(to_rgb(ARROW_COLOUR))
        assert _pixels_near(pixels, red) > 20, "no flow arrow drawn"
        browser.click(page, "#flow")
        assert _pixels_near(browser.screenshot(page, "#plot"), red) < 5, "the flow toggle left the arrows"
        browser.click(page, "#instances")
        np.testing.assert_allclose(_scene_centre(browser.screenshot(page, "#plot"), 0, 2),
                                   np.array(Image.new("RGB", (1, 1), _instance_colours()[1]).getpixel((0, 0))),
                                   atol=12, err_msg="instance 1's colour")
        before = browser.renders(page)
        page.click("#play")
        browser.wait_drawn(page, before + 1)  # two frames played
        page.click("#play")
        assert page.eval_on_selector("#time", "slider => Number(slider.value)") != 2, "play did not move the slider"
        box = page.locator("#plot").bounding_box()  # zoom the left view: the right one follows
        page.mouse.move(box["x"] + box["width"] / 4, box["y"] + box["height"] / 2)
        before = browser.renders(page)
        page.mouse.wheel(0, -400)
        browser.wait_drawn(page, before)
        ratios = page.evaluate("() => ['scene', 'scene2'].map(s => document.getElementById('plot').layout[s]"
                               ".aspectratio.x)")
        assert ratios[0] > 1.01 and ratios[0] == pytest.approx(ratios[1]), f"zoom not shared: {ratios}"
        legend = page.inner_text("#legend")
        assert SEQ in legend and "held" in legend and "100.0" in legend
        assert page.locator("#cameras img").count() == 6
        assert not errors, errors


# --------------------------------------------------------------------------- Rerun
def test_cli_writes_a_rerun_recording(built, tmp_path):
    pytest.importorskip("rerun", reason="rerun-sdk is not installed (pip install -e '.[rerun]')")
    from rerun.chunk import RrdReader

    root, pred = built
    out = tmp_path / "sequence.rrd"
    assert main(["viz", "--data", str(root), "--pred", str(pred), "--sequence", SEQ, "--rerun", str(out)]) == 0
    chunks = list(RrdReader(out).stream().to_chunks())
    entities = {chunk.entity_path for chunk in chunks}
    base = f"/{SEQ}"
    assert {f"{base}/ground_truth/gmo", f"{base}/ground_truth/gso", f"{base}/ground_truth/flow", f"{base}/pred/gmo",
            f"{base}/cameras/CAM_FRONT", f"{base}/cameras/CAM_FRONT/image"} <= entities
    gmo = [chunk for chunk in chunks if chunk.entity_path == f"{base}/ground_truth/gmo"]
    assert all("t" in chunk.timeline_names for chunk in gmo) and sum(chunk.num_rows for chunk in gmo) == NF + 1
