"""Paths built from dataset contents (scene names, split names, sequence ids, file names in
tables, the tokens that name nuScenes-Occupancy files) and from what a built root stores (the
camera and LiDAR paths of a sequence's JSON, the key frames its npz links to): the one place
that checks them, for reading as well as writing, so that nothing is read or written outside
its root.

A name from a dataset is trusted only as a plain relative path: no absolute path or drive, no
``..`` component, no NUL, no backslash (a Windows separator), and (``safe_name``) no separator
at all. The check is on the text, not on the resolved path: a dataset's own symbolic links
(``samples -> /disk2/samples``) stay allowed.
"""

from __future__ import annotations

import os
from pathlib import Path, PurePosixPath, PureWindowsPath

from cam4docc.errors import UserError


class UnsafePathError(UserError, ValueError):
    """A name from a dataset that would reach outside its root; the message names the record."""


def _problem(name: object) -> str | None:
    """Why ``name`` is not a plain relative path, or None when it is one."""
    if not isinstance(name, str) or not name:
        return "is empty or not text"
    if "\0" in name or "\\" in name:
        return "holds a NUL or a backslash"
    if PurePosixPath(name).is_absolute() or PureWindowsPath(name).drive:
        return "is an absolute path"
    if ".." in PurePosixPath(name).parts:
        return "holds a '..' component"
    return None


def safe_name(name: object, what: str) -> str:
    """``name`` when it is one plain path component (a scene name, split, sequence id); else
    UnsafePathError naming ``what`` (the record it came from)."""
    problem = _problem(name)
    if problem is None and "/" in name:
        problem = "holds a '/'"
    elif problem is None and name == ".":
        problem = "is '.'"
    if problem:
        raise UnsafePathError(f"{what}: {name!r} {problem}; a name from the data must be a plain file name")
    return name


def safe_child(root: str | os.PathLike, name: object, what: str) -> Path:
    """``root / name`` when ``name`` is a plain relative path (``samples/CAM_FRONT/x.jpg``);
    else UnsafePathError naming ``what``."""
    problem = _problem(name)
    if problem:
        raise UnsafePathError(f"{what}: {name!r} {problem}; refusing a path outside {root}")
    return Path(root) / name


def check_writable(path: str | os.PathLike, what: str) -> None:
    """UserError unless a file can be created at ``path`` (checked before the work whose result
    it will hold, so that the result is not lost): its nearest existing folder must be writable."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{what} {path}: is a folder, not a file")
    folder = path.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir() or not os.access(folder, os.W_OK | os.X_OK):
        raise UserError(f"{what} {path}: cannot write in {folder}")
