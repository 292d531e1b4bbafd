"""Size and speed of the HTML viewer (``cam4docc viz --html``) on one full 512 x 512 x 40 sequence.

The scene is ``bench_viz.make_street`` (a ground sheet, building blocks, 34 cars, 8 pedestrians)
with its lagged forecast beside it. Prints the seconds to write the page, its size, the cubes each
3D view shows, and, in headless Chromium (software WebGL), the time from navigation start to the
first drawn picture and the mean time to draw a slider step.

    python benchmarks/bench_viewer.py [--task 3] [--gmo-budget N] [--gso-budget N] [--json FILE] [--keep DIR]
"""

from __future__ import annotations

import base64
import json
import re
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from cam4docc.viz.html import ViewerConfig, write_html

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_viz import NF, SEQUENCE, street_and_forecast  # noqa: E402
from common import make_parser, report  # noqa: E402


def browser_timings(path: Path) -> dict[str, float]:
    """First render (ms after navigation start) and the mean slider step (ms) in headless Chromium."""
    from cam4docc.viz import browser

    with browser.open_viewer(path, timeout_s=300) as (page, errors):
        first = page.evaluate("window.cam4docc.firstRender")
        steps = []
        for t in range(1, NF + 1):
            start = time.perf_counter()
            browser.set_frame(page, t)
            steps.append(time.perf_counter() - start)
        if errors:
            raise RuntimeError(f"the page reported errors: {errors}")
    return {"first_render_ms": round(first), "slider_step_ms": round(1000 * sum(steps) / len(steps))}


def main(argv: list[str] | None = None) -> int:
    parser = make_parser(__doc__)
    parser.add_argument("--keep", help="write the scene and the page here instead of a temporary folder")
    parser.add_argument("--task", type=int, default=3)
    defaults = ViewerConfig()
    parser.add_argument("--gmo-budget", type=int, default=defaults.gmo_budget, help="GMO cubes per frame and layer")
    parser.add_argument("--gso-budget", type=int, default=defaults.gso_budget, help="GSO cubes per frame and layer")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(args.keep or tmp)
        root, pred = street_and_forecast(base, args.task)
        page = base / "viewer.html"
        config = ViewerConfig(task=args.task, gmo_budget=args.gmo_budget, gso_budget=args.gso_budget)
        start, cpu = time.perf_counter(), time.process_time()
        write_html(root, [SEQUENCE], page, forecasts={"lagged": pred}, config=config)
        figures = {"grid": "512 x 512 x 40", "task": args.task, "budgets": f"{args.gmo_budget} / {args.gso_budget}",
                   "write_seconds": round(time.perf_counter() - start, 2),
                   "write_cpu_seconds": round(time.process_time() - cpu, 2),
                   "file_mb": round(page.stat().st_size / 2**20, 2)}
        figures |= cube_counts(page)
        try:
            figures |= browser_timings(page)
        except (ImportError, FileNotFoundError) as error:
            figures["browser"] = f"not measured: {error}"
    report("viewer_first_render_ms", figures.get("first_render_ms", float("nan")), "ms", figures, args.json)
    return 0


def cube_counts(page: Path) -> dict[str, str]:
    """Per layer: the cube edge and the most cubes a frame shows, GMO and GSO, read back from the page."""
    text = page.read_text()
    data = json.loads(re.search(r'id="cam4docc-data">(.*?)</script>', text, re.S).group(1).replace("<\\/", "</"))
    counts = {}
    for layer in data["sequences"][0]["layers"]:
        for kind in ("gmo", "gso"):
            cubes = layer[kind]
            shown = np.unpackbits(np.frombuffer(base64.b64decode(cubes["shown"]), np.uint8)).reshape(
                -1, (cubes["count"] + 7) // 8 * 8)
            counts[f"{layer['name']} {kind}"] = f"{int(shown.sum(axis=1).max())} cubes of {cubes['size']} voxel(s)"
    return counts


if __name__ == "__main__":
    sys.exit(main())
