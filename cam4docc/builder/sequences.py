"""Sequences: windows of N = Np + Nf + 1 consecutive key frames inside one scene."""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class Window:
    """One sequence: key frames ``start .. start + Np + Nf`` of a scene; ``present`` = start + Np."""

    scene_name: str
    start: int
    num_past: int
    num_future: int

    @property
    def present(self) -> int:
        return self.start + self.num_past

    @property
    def stop(self) -> int:
        """One past the last frame index."""
        return self.start + self.num_past + self.num_future + 1

    @property
    def frame_indices(self) -> range:
        return range(self.start, self.stop)

    @property
    def sequence_id(self) -> str:
        return sequence_id(self.scene_name, self.present)


def sequence_id(scene_name: str, present_index: int) -> str:
    """``scene-0061`` and present frame 2 -> ``scene-0061_0002``."""
    return f"{scene_name}_{present_index:04d}"


def scene_windows(scene_name: str, num_frames: int, num_past: int, num_future: int) -> list[Window]:
    """Every window of Np + Nf + 1 consecutive key frames in a scene of ``num_frames`` frames
    (none when the scene is shorter than a window)."""
    length = num_past + num_future + 1
    return [Window(scene_name, start, num_past, num_future) for start in range(max(0, num_frames - length + 1))]


def shard_of(items: list, shard: tuple[int, int]) -> list:
    """Round-robin part ``i`` of ``n`` of a list (``shard = (i, n)``, 0 <= i < n): the parts of
    all shards are disjoint and together are the whole list."""
    index, count = shard
    if count < 1 or not 0 <= index < count:
        raise ValueError(f"shard {index}/{count}: need 0 <= i < n")
    return items[index::count]


def parse_shard(text: str) -> tuple[int, int]:
    """``"2/8"`` -> (2, 8); shards are numbered 0..n-1."""
    try:
        index, count = (int(part) for part in text.split("/"))
    except ValueError:
        raise ValueError(f"--shard {text!r}: expected i/n, e.g. 0/4") from None
    shard_of([], (index, count))
    return index, count
