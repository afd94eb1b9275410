"""``meshreg image``: the Anny-topology body from one foreground mask with single-image LVD (issue 9).

The mask is cropped to the person and framed as in training (the taller side of the silhouette at
``fill`` of the half-image), LVD descends in the camera's normalised frame, and the result is written
as a mesh in metres, z up, front toward -y, at a nominal height: one image cannot tell a tall body
far away from a short one near by (weak perspective), so the size assumes the silhouette's taller
side is 1.7 m (``NOMINAL_M``). An overlay PNG shows the projected mesh on the input.
"""
from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import torch

from meshreg.errors import MeshregError
from meshreg.image_fit import silhouette_iou as mask_iou  # noqa: F401  (IoU of a projected mesh with a mask)
from meshreg.image_fit import to_pixels

NOMINAL_M = 1.7
MODEL = Path(__file__).parent / "models" / "lvd_image.safetensors"


@functools.lru_cache(maxsize=2)
def load_model(path: str | None = None):
    from meshreg import body
    from meshreg.methods.lvd.image import ImageLVD, ImageLvdConfig
    from meshreg.weights import load_weights

    tensors, card = load_weights(path or MODEL)
    model = ImageLVD(body.rest_vertices(), ImageLvdConfig(**card["model_config"]))
    model.load_state_dict(tensors)
    return model.eval()


def read_mask(path, mask_path=None) -> tuple[np.ndarray, np.ndarray]:
    """(image (H, W, 3) float in [0, 1], mask (H, W) bool) from a mask PNG, an RGBA cut-out, or a
    photo with ``mask_path``. Raises MeshregError on anything else."""
    from PIL import Image, UnidentifiedImageError

    def load(p):
        try:
            with Image.open(p) as im:
                im.load()
                return im.copy()
        except FileNotFoundError:
            raise MeshregError(f"{p}: no such file") from None
        except (UnidentifiedImageError, OSError) as exc:
            raise MeshregError(f"{p}: not a readable image ({type(exc).__name__})") from None

    im = load(path)
    rgb = np.asarray(im.convert("RGB"), np.float64) / 255
    if mask_path is not None:
        m = load(mask_path)
        if m.size != im.size:
            raise MeshregError(f"{mask_path}: the mask is {m.size[0]}x{m.size[1]}, the image {im.size[0]}x{im.size[1]}")
        mask = np.asarray(m.convert("L"), np.float64) / 255 > 0.5
    elif im.mode in ("RGBA", "LA") and np.asarray(im.getchannel("A")).min() < 128:
        mask = np.asarray(im.getchannel("A")) >= 128
    else:
        grey = np.asarray(im.convert("L"), np.float64) / 255
        if np.mean((grey > 0.1) & (grey < 0.9)) > 0.02:
            raise MeshregError(f"{path}: a photo needs --mask MASK.png (meshreg has no person segmentation); "
                               "or pass a black-and-white mask or an RGBA cut-out")
        mask = grey > 0.5
    if mask.sum() < 50:
        raise MeshregError(f"{path}: the mask is (nearly) empty: {int(mask.sum())} foreground pixels")
    if mask.all():
        raise MeshregError(f"{path}: the mask covers the whole image; foreground must be white on black")
    return rgb, mask


def frame_mask(mask: np.ndarray, res: int, fill: float, image: np.ndarray | None = None):
    """(res, res) float32 mask framed as in training, and the 2x3 affine from its pixel (col, row)
    to the input's pixel coordinates; with ``image`` (H, W, 3) also that image framed the same way,
    (res, res, 3)."""
    from scipy import ndimage

    ys, xs = np.nonzero(mask)
    cy, cx = 0.5 * (ys.min() + ys.max() + 1), 0.5 * (xs.min() + xs.max() + 1)
    half = 0.5 * max(ys.max() + 1 - ys.min(), xs.max() + 1 - xs.min())  # input pixels
    k = half / (fill * res / 2)  # input pixels per framed pixel
    a = np.array([[k, 0.0, cx - k * res / 2], [0.0, k, cy - k * res / 2]])  # (col, row, 1) -> input
    rows, cols = np.mgrid[:res, :res] + 0.5
    src = [k * rows + a[1, 2] - 0.5, k * cols + a[0, 2] - 0.5]
    out = ndimage.map_coordinates(mask.astype(np.float32), src, order=1, cval=0.0) > 0.5
    if image is None:
        return out.astype(np.float32), a
    framed = np.stack([ndimage.map_coordinates(image[..., c].astype(np.float32), src, order=1, mode="nearest")
                       for c in range(image.shape[-1])], -1)
    return out.astype(np.float32), a, framed


def predict_mask(model, mask: np.ndarray, image: np.ndarray | None = None, snap: bool = True, snap_res: int = 256,
                 snap_options=None) -> dict:
    """The body from a (H, W) bool mask (and the photo (H, W, 3) it cuts out, whose shading a
    shading model reads): vertices (V, 3) metres (nominal height), normalised vertices (V, 3),
    LVD's own normalised vertices before the silhouette snap (V, 3), confidence (V,), input-pixel
    projections (V, 2), iterations, seconds per stage, the snap's rounds, and the framing affine (2, 3).

    snap: move the vertices in the image plane onto the mask (:mod:`meshreg.image_fit`), on the
    mask framed at ``snap_res``."""
    import time

    from meshreg import body
    from meshreg.image_fit import snap_to_silhouette
    from meshreg.methods.lvd.image import network_input

    cfg = model.cfg
    t = time.perf_counter()
    if cfg.shading and image is not None:
        framed, a, framed_image = frame_mask(mask, cfg.res, cfg.fill, image)
    else:
        (framed, a), framed_image = frame_mask(mask, cfg.res, cfg.fill), None
    inputs = network_input(framed > 0.5, framed_image, cfg)
    x, last, hist = model.descend(torch.from_numpy(inputs)[None])
    x = x.double().numpy()
    seconds = {"lvd": time.perf_counter() - t}
    lvd_x, rounds = x, []
    if snap:
        t = time.perf_counter()
        fine, _ = frame_mask(mask, snap_res, cfg.fill)
        x, rounds = snap_to_silhouette(x, body.faces(), fine > 0.5, snap_options)
        seconds["snap"] = time.perf_counter() - t
    pix = normalised_to_pixels(x, a, cfg.res)
    scale = NOMINAL_M / (2 * cfg.fill)  # metres per normalised unit for a 1.7 m silhouette
    verts = np.stack([x[:, 0], x[:, 2], x[:, 1]], 1) * scale  # camera (u, v, d) -> canonical (x, y=d, z=v)
    conf = np.exp(-(last.double().numpy() / 0.01) ** 2)
    return {"vertices": verts, "normalised": x, "lvd_normalised": lvd_x, "confidence": conf, "pixels": pix,
            "iterations": len(hist), "seconds": seconds, "snap": rounds, "framing": a,
            "shading": bool(inputs.shape[0] > 1 and np.abs(inputs[1]).max() > 0)}


def normalised_to_pixels(x: np.ndarray, framing: np.ndarray, res: int) -> np.ndarray:
    """(V, 2) input-pixel (col, row) of normalised vertices x (V, 3) under a :func:`frame_mask` affine."""
    framed = to_pixels(x[:, :2], res)
    return framed * np.diag(framing[:, :2]) + framing[:, 2]


def write_overlay(path, image: np.ndarray, projected: np.ndarray, mask: np.ndarray, forbid=()) -> None:
    """PNG: the input (grey), the mask's outline (green) and the projected mesh (red, half opaque)."""
    from scipy import ndimage

    from meshreg.io_utils import atomic_path
    from PIL import Image

    grey = image.mean(-1, keepdims=True).repeat(3, -1) * 0.8
    out = grey.copy()
    out[projected] = 0.5 * out[projected] + 0.5 * np.array([1.0, 0.15, 0.1])
    edge = mask & ~ndimage.binary_erosion(mask)
    out[edge] = [0.1, 1.0, 0.2]
    with atomic_path(path, forbid) as tmp:
        Image.fromarray((np.clip(out, 0, 1) * 255).astype(np.uint8)).save(tmp, format="PNG")
