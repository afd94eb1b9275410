"""Writing files safely: a temporary file in the same folder, then an atomic rename."""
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
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600: give the file the usual permissions
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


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
