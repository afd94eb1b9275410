"""Writing files safely: a temporary file in the same folder, then an atomic rename; and, with
:func:`all_or_nothing`, several outputs that appear together or not at all."""
from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from meshreg.errors import MeshregError


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, forbid: tuple = ()):
    """Yield a temporary path next to ``path``; rename it onto ``path`` on success.

    ``forbid``: input paths that must never be overwritten.
    """
    path = Path(path)
    for other in forbid:
        if other is not None and Path(other).exists() and path.exists() and path.resolve() == Path(other).resolve():
            raise MeshregError(f"output path {path} is the input path; choose another")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.exists():
        parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix or ".tmp", dir=parent)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    staged = False
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600: give the file the usual permissions
        if _STAGED is not None:  # inside all_or_nothing: renamed with the others at its end
            _STAGED.append((tmp, path))
            staged = True
        else:
            os.replace(tmp, path)
    finally:
        if not staged and os.path.exists(tmp):
            os.unlink(tmp)


_STAGED: list | None = None  # (temporary, final) paths written inside all_or_nothing


@contextlib.contextmanager
def all_or_nothing():
    """Every file written through :func:`atomic_path` inside the block stays a temporary file until
    the block ends; then all are renamed into place, or, if the block raised, all are deleted (a
    command that fails half-way, say while drawing its picture, leaves none of its outputs). Nested
    blocks join the outer one."""
    global _STAGED
    if _STAGED is not None:
        yield
        return
    _STAGED = []
    try:
        yield
        for tmp, path in _STAGED:
            os.replace(tmp, path)
    finally:
        for tmp, _ in _STAGED:
            if os.path.exists(tmp):
                os.unlink(tmp)
        _STAGED = None


def save_json(path, obj, forbid: tuple = ()) -> None:
    with atomic_path(path, forbid) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, default=_json_default) + "\n")


def save_npy(path, array, forbid: tuple = ()) -> None:
    with atomic_path(path, forbid) as tmp:
        with open(tmp, "wb") as fh:
            np.save(fh, np.asarray(array))


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def load_config(cls, path):
    """A dataclass ``cls`` from a JSON file of its fields; MeshregError (one line) on an unreadable
    file or an unknown field."""
    import dataclasses

    try:
        raw = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise MeshregError(f"{path}: unreadable training config ({exc})") from None
    if not isinstance(raw, dict):
        raise MeshregError(f"{path}: a training config is a JSON object of settings")
    unknown = set(raw) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
        raise MeshregError(f"{path}: unknown training settings {', '.join(sorted(unknown))}")
    return cls(**raw)
