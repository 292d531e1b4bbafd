"""The build run: every sequence of a source, in parallel over scenes, resumable, summarised.

Resumable: a sequence whose two files exist (``io.sequence_exists``) is skipped, a key frame's
fine-label file that exists is not written again; files are written atomically and
deterministically, so a build killed and restarted ends with the same bytes as one that ran
through. ``shard = (i, n)`` builds scenes i, i + n, i + 2n, ... of the name-sorted scene list, so
n machines can share one output folder.
"""

from __future__ import annotations

import ctypes
import dataclasses
import multiprocessing
import signal
import time
from collections import Counter
from pathlib import Path
from typing import Any

from tqdm import tqdm

from cam4docc.builder.assemble import InputError, SceneContext, build_sequence
from cam4docc.builder.config import BuildConfig
from cam4docc.builder.sequences import scene_windows, sequence_id, shard_of
from cam4docc.config import save_config, to_dict
from cam4docc.geometry import GeometryError, VoxelGrid
from cam4docc.io.atomic import atomic_write_json
from cam4docc.io.fine import frame_path, write_frame
from cam4docc.io.labels import DatasetIndex, LabelFormatError, read_index, sequence_exists, write_index, write_sequence
from cam4docc.io.paths import safe_name


class BuildError(ValueError):
    """A build input is bad and ``skip_bad`` is off; the message names the file or record."""


@dataclasses.dataclass
class _State:
    source: Any
    out: Path
    config: BuildConfig
    skip_bad: bool


_STATE: _State | None = None  # set in the parent before forking workers


def run_build(
    source,
    out,
    config: BuildConfig,
    workers: int = 1,
    shard: tuple[int, int] = (0, 1),
    skip_bad: bool = False,
    progress: bool = True,
) -> dict[str, Any]:
    """Build every sequence of ``source``'s scenes in ``shard`` into ``out``; returns the summary
    (also written as ``out/build_summary.json``, with ``out/build_config.yaml``)."""
    global _STATE
    if config.preset == "reference" and source.name != "nuscenes":
        # (its categories are matched by the nuScenes names, builder.reference_mode: any other
        # source's boxes would all be dropped, and every sequence built without a GMO voxel)
        raise BuildError(f"build.preset=reference follows the reference's nuScenes label code, which keeps the "
                         f"categories named vehicle.* and human.*; {source.name} names them otherwise: build "
                         "it with the default preset")
    start = time.perf_counter()
    todo, num_sequences, skipped = _plan_scenes(source, config, shard)  # (refuses bad names before any writing)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if shard == (0, 1):  # a killed build's half-written files (other shards may be writing theirs right now)
        for stale in out.rglob(".*.tmp"):
            stale.unlink(missing_ok=True)
    _write_or_check_index(out, source, config)
    save_config(config, out / "build_config.yaml")

    _STATE = _State(source, out, config, skip_bad)
    stats: Counter = Counter()
    existing = 0
    bar = tqdm(total=num_sequences, unit="seq", desc="build", disable=not progress)
    try:
        if workers > 1 and len(todo) > 1 and "fork" in multiprocessing.get_all_start_methods():
            # fork: workers share the parent's loaded devkit tables instead of re-reading them.
            with multiprocessing.get_context("fork").Pool(min(workers, len(todo)), _die_with_parent) as pool:
                for result in pool.imap_unordered(_build_scene, todo):
                    existing += _collect(result, stats, skipped, bar)
        else:
            for info in todo:
                existing += _collect(_build_scene(info), stats, skipped, bar)
    finally:
        bar.close()
        _STATE = None

    seconds = time.perf_counter() - start
    written = stats.pop("sequences", 0)
    summary = {
        "source": source.name,
        "version": source.version,
        "dataroot": str(source.dataroot),
        "out": str(out),
        "shard": f"{shard[0]}/{shard[1]}",
        "workers": workers,
        "with_fine": bool(source.has_occupancy),
        "scenes": len(todo),
        "sequences": num_sequences,
        "sequences_written": written,
        "sequences_existing": existing,
        "sequences_skipped": sum(item["sequences"] for item in skipped),
        "instances": stats.pop("instances", 0),
        "bytes_written": stats.pop("bytes", 0),
        "instances_per_class": _group(stats, "instances/"),
        "dropped_instances": _group(stats, "dropped_instances/"),
        "voxels": _group(stats, "voxels/"),
        "skipped": sorted(skipped, key=lambda item: item["scene"]),
        "seconds": round(seconds, 3),
        "sequences_per_second": round(written / seconds, 3) if seconds > 0 else None,
        "config": to_dict(config),
    }
    name = "build_summary.json" if shard == (0, 1) else f"build_summary_shard{shard[0]}of{shard[1]}.json"
    atomic_write_json(out / name, summary)
    return summary


def _plan_scenes(source, config: BuildConfig, shard: tuple[int, int]) -> tuple[list, int, list[dict[str, Any]]]:
    """The scenes of ``shard`` to build, their number of sequences, and the skipped scenes with
    the reason (in no split, too short). Refuses the whole build (UnsafePathError, BuildError)
    when any scene's name or split is not a plain name, or two scenes share a name."""
    infos = sorted(source.scenes(), key=lambda info: info.name)
    token_of_name: dict[str, str] = {}
    for info in infos:  # every name becomes a file name under `out`: refuse the whole build before writing any
        safe_name(info.name, f"scene {info.token}: scene name (scene.json)")
        if info.split is not None:
            safe_name(info.split, f"scene {info.name}: split name")
        # two scenes of one name would write the same files: the second found the first's and built nothing
        other = token_of_name.setdefault(info.name, info.token)
        if other != info.token:
            raise BuildError(f"scene.json: scenes {other} and {info.token} are both named {info.name!r}; "
                             "a scene's name names its sequences' files, so it must be unique")
    skipped: list[dict[str, Any]] = []
    todo, num_sequences = [], 0
    for info in shard_of(infos, shard):
        windows = scene_windows(info.name, info.num_frames, config.sequence.num_past, config.sequence.num_future)
        if info.split is None:
            skipped.append({"scene": info.name, "sequences": len(windows), "reason": "scene is in no split"})
        elif not windows:
            skipped.append({"scene": info.name, "sequences": 0, "reason": f"only {info.num_frames} key frames"})
        else:
            todo.append(info)
            num_sequences += len(windows)
    return todo, num_sequences, skipped


def _die_with_parent() -> None:
    """Pool initializer: on Linux a worker gets SIGKILL when the build process dies, so a killed
    build leaves no orphan that goes on writing (prctl PR_SET_PDEATHSIG; elsewhere a no-op)."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)
    except (OSError, AttributeError):
        pass


def _group(stats: Counter, prefix: str) -> dict[str, int]:
    return {key[len(prefix):]: int(value) for key, value in sorted(stats.items()) if key.startswith(prefix)}


def _collect(result: dict[str, Any], stats: Counter, skipped: list, bar) -> int:
    stats.update(result["stats"])
    skipped.extend(result["skipped"])
    bar.update(result["windows"])
    return result["existing"]


def _source_options(source) -> dict:
    """A source's own resolved options (Lyft's visibility rule, ...), for index.json."""
    options = source.resolved_options()
    return {"source_options": options} if options else {}


def _write_or_check_index(out: Path, source, config: BuildConfig) -> None:
    index = DatasetIndex(
        grid=VoxelGrid.from_config(config.grid),
        num_past=config.sequence.num_past,
        num_future=config.sequence.num_future,
        source=source.name,
        version=source.version,
        dataroot=str(Path(source.dataroot).resolve()),
        has_fine=bool(source.has_occupancy),
        frame_interval=float(source.frame_interval),
        options={**config.label_options(), "splits": source.splits, **_source_options(source)},
    )
    if (out / "index.json").exists():
        try:
            old = read_index(out).to_json()
        except LabelFormatError as error:
            raise BuildError(f"{out}: holds a broken or foreign index.json ({error}); use a new --out") from error
        if old != index.to_json():
            keys = sorted(k for k in index.to_json() if old.get(k) != index.to_json()[k])
            raise BuildError(
                f"{out}/index.json: this folder holds a build with different {', '.join(keys)}; "
                "use a new --out (or the same options) to resume"
            )
    write_index(out, index)


def _bad(state: _State, result: dict, scene: str, sequences: list[str], error: Exception) -> None:
    if not state.skip_bad:
        raise BuildError(str(error)) from error
    result["skipped"].append({"scene": scene, "sequences": len(sequences), "ids": sequences, "reason": str(error)})


def _build_scene(info) -> dict[str, Any]:
    """Worker: build the unfinished windows of one scene."""
    state = _STATE
    config = state.config
    windows = scene_windows(info.name, info.num_frames, config.sequence.num_past, config.sequence.num_future)
    todo = [w for w in windows if not _finished(state, info.split, w)]
    result = {"windows": len(windows), "existing": len(windows) - len(todo), "stats": Counter(), "skipped": []}
    if not todo:
        return result
    from cam4docc.sources import SourceError

    try:
        scene = state.source.scene(info.token)
        if len(scene.frames) != info.num_frames:  # the windows above were cut from nbr_samples
            raise SourceError(
                f"scene {info.name} ({info.token}): scene.json says nbr_samples = {info.num_frames}, but its chain "
                f"of samples from first_sample_token has {len(scene.frames)}; the scene and sample tables disagree "
                "(a cut or damaged table)"
            )
        context = SceneContext(scene, config, state.source.dataroot, bool(state.source.has_occupancy))
    except (SourceError, GeometryError, ValueError) as error:
        _bad(state, result, info.name, [w.sequence_id for w in todo], error)
        return result
    written: set[str] = set()  # key frames of this scene already on disk
    for window in todo:
        try:
            context.check_inputs(window)
            built = build_sequence(context, window)
        except (InputError, GeometryError) as error:
            _bad(state, result, info.name, [window.sequence_id], error)
            continue
        built.stats["bytes"] = _write_frames(state.out, info.split, built.frames, written)
        write_sequence(state.out, built.meta, built.gmo, built.centres, built.fine)
        base = state.out / info.split / window.sequence_id
        built.stats["bytes"] += base.with_suffix(".npz").stat().st_size + base.with_suffix(".json").stat().st_size
        result["stats"].update(built.stats)
    return result


def _finished(state: _State, split: str, window) -> bool:
    """Both files of the sequence exist, and (with fine labels) the key frames it links to."""
    if not sequence_exists(state.out, split, window.sequence_id):
        return False
    frames = [sequence_id(window.scene_name, k) for k in range(window.present, window.stop)]
    return not state.source.has_occupancy or all(frame_path(state.out, split, name).is_file() for name in frames)


def _write_frames(out: Path, split: str, frames: dict, written: set[str]) -> int:
    """Write the key frames a sequence links to that are not on disk yet (a resumed build finds
    those of its first run); returns the bytes written."""
    size = 0
    for name, frame in frames.items():
        path = frame_path(out, split, name)
        if name not in written and not path.is_file():
            size += write_frame(path, frame)
        written.add(name)
    return size
