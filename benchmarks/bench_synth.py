"""Synthetic-world generation speed for the ``full`` preset (1600 x 900 images, 32 x 1084
LiDAR rays, 512 x 512 x 40 occupancy, nuScenes-like density).

Generates ``--scenes`` scenes of ``--frames`` key frames into a temporary folder and reports
seconds per key frame (all six cameras, the LiDAR sweep, the occupancy file, the JSON tables),
the split by stage (wall clock), CPU seconds per key frame (less sensitive to other load on the
machine), annotated objects per key frame and bytes written per key frame.
"""

from __future__ import annotations

import json
import resource
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import make_parser, report  # noqa: E402

from cam4docc.synthetic import generate  # noqa: E402


def _cpu_seconds() -> float:
    """CPU time of this process and its finished worker processes, seconds."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--preset", default="full", choices=["mini", "full"])
    parser.add_argument("--scenes", type=int, default=1)
    parser.add_argument("--frames", type=int, default=4, help="key frames per scene")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_synth_") as folder:
        started, cpu_started = time.perf_counter(), _cpu_seconds()
        info = generate(Path(folder) / "world", preset=args.preset, seed=args.seed, num_scenes=args.scenes,
                        frames_per_scene=args.frames, workers=args.workers, progress=False)
        elapsed, cpu = time.perf_counter() - started, _cpu_seconds() - cpu_started
        result = json.loads((info.dataroot / "synth_result.json").read_text())
        size = sum(p.stat().st_size for p in info.dataroot.rglob("*") if p.is_file())
    frames = result["key_frames"]
    stages = {}
    for scene in result["per_scene"]:
        for stage, seconds in scene["seconds"].items():
            stages[stage] = stages.get(stage, 0.0) + seconds
    figures = {"preset": args.preset, "scenes": args.scenes, "key_frames": frames, "workers": args.workers,
               "image_size": list(info.options.image_size), "seconds_total": round(elapsed, 2),
               "cpu_seconds_per_key_frame": round(cpu / frames, 3),  # robust to a busy machine
               **{f"seconds_per_key_frame_{stage}": round(value / frames, 3) for stage, value in stages.items()},
               "annotated_objects_per_key_frame_mean": result["annotated_objects_per_key_frame"]["mean"],
               "annotated_objects_per_key_frame_min": result["annotated_objects_per_key_frame"]["min"],
               "megabytes_per_key_frame": round(size / frames / 1e6, 2)}
    report("synth_seconds_per_key_frame", round(elapsed / frames, 3), "s", figures, args.json)


if __name__ == "__main__":
    main()
