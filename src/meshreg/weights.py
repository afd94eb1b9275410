"""Safe weights: safetensors only, each file checked against the checksum in its model card.

A weights file ``NAME.safetensors`` ships beside ``NAME.card.json``, whose ``sha256`` field is
the hex digest of the file. Loading never unpickles anything: safetensors holds raw tensors
and a JSON header only, and pickle-based formats (.pt, .pth, .pkl, .bin) are refused.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

from meshreg.errors import MeshregError

PICKLED = (".pt", ".pth", ".pkl", ".pickle", ".bin", ".ckpt")


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def card_path(weights: str | Path) -> Path:
    p = Path(weights)
    return p.with_name(p.name.removesuffix(".safetensors") + ".card.json")


def load_card(weights: str | Path) -> dict:
    """The model card (dict) of a weights file; raises MeshregError if missing or unreadable."""
    cp = card_path(weights)
    if not cp.exists():
        raise MeshregError(f"{weights}: no model card {cp.name} beside it; refusing unverified weights")
    try:
        card = json.loads(cp.read_text())
    except (OSError, ValueError) as exc:
        raise MeshregError(f"{cp}: unreadable model card ({exc})") from None
    if not isinstance(card, dict) or not isinstance(card.get("sha256"), str):
        raise MeshregError(f"{cp}: the model card has no 'sha256' string")
    return card


def load_weights(path: str | Path) -> tuple[dict, dict]:
    """Verified tensors {name: torch.Tensor} and the model card of ``path``.

    Raises MeshregError (one line) on a missing, pickled, tampered or corrupted file.
    """
    path = Path(path)
    if path.suffix.lower() in PICKLED:
        raise MeshregError(f"{path}: pickled weights can run code and are refused; use .safetensors")
    if path.suffix.lower() != ".safetensors":
        raise MeshregError(f"{path}: weights must be a .safetensors file")
    if not path.is_file():
        raise MeshregError(f"{path}: no such weights file")
    card = load_card(path)
    digest = sha256_file(path)
    if digest != card["sha256"]:
        raise MeshregError(f"{path}: checksum {digest[:12]}... does not match its model card ({card['sha256'][:12]}...); the file is corrupted or was modified")
    from safetensors.torch import load_file

    try:
        tensors = load_file(str(path))
    except Exception as exc:  # a valid checksum of a broken file (the card was made from it)
        raise MeshregError(f"{path}: not a readable safetensors file ({str(exc).splitlines()[0][:120] if str(exc) else type(exc).__name__})") from None
    return tensors, card


def save_weights(path: str | Path, tensors: dict, card: dict) -> dict:
    """Write tensors as safetensors and the card (with its sha256) beside them, atomically."""
    from safetensors.torch import save_file

    from meshreg.io_utils import atomic_path, save_json

    path = Path(path)
    with atomic_path(path) as tmp:
        save_file({k: v.contiguous() for k, v in tensors.items()}, str(tmp))
    card = {**card, "sha256": sha256_file(path), "bytes": path.stat().st_size}
    save_json(card_path(path), card)
    return card
