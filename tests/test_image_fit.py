"""Silhouette snap of single-image LVD (issue 9), the shading input and warm starts."""
import numpy as np
import pytest
import torch

from meshreg import body, image_fit
from meshreg.image_render import framing_camera, render
from meshreg.methods.lvd import image as IL


@pytest.fixture(scope="module")
def shot():
    v, f = body.rest_vertices(), body.faces()
    cam = framing_camera(v, (96, 96), yaw=25.0, fill=0.85)
    return IL.normalised_truth(v, cam), f, render(v, f, cam)


def test_snap_keeps_a_body_that_is_on_its_mask(shot):
    x, f, out = shot
    y, hist = image_fit.snap_to_silhouette(x, f, out.mask)
    moved = np.linalg.norm(y[:, :2] - x[:, :2], axis=1) / 2 * 96  # pixels
    assert hist[0]["iou"] > 0.99 and hist[-1]["iou"] > 0.95 and np.median(moved) < 0.25 and moved.max() < 1.5
    assert np.array_equal(y[:, 2], x[:, 2])  # depth is never touched


def test_snap_pulls_a_misplaced_body_onto_the_mask(shot):
    x, f, out = shot
    off = x.copy()
    off[:, 0] += 0.03  # shifted right by 1.4 pixels
    y, hist = image_fit.snap_to_silhouette(off, f, out.mask)
    before = image_fit.silhouette_iou(image_fit.to_pixels(off[:, :2], 96), -off[:, 2], f, out.mask)[0]
    after = image_fit.silhouette_iou(image_fit.to_pixels(y[:, :2], 96), -y[:, 2], f, out.mask)[0]
    assert before < 0.7 and after > 0.8 and hist[-1]["iou"] == pytest.approx(after)
    err_before = np.abs(off[:, :2] - x[:, :2]).mean()
    assert np.abs(y[:, :2] - x[:, :2]).mean() < 0.75 * err_before  # toward the truth, not just anywhere


def test_snap_on_an_empty_or_full_mask_stays_finite(shot):
    x, f, _ = shot
    for m in (np.zeros((32, 32), bool), np.ones((32, 32), bool)):
        y, _ = image_fit.snap_to_silhouette(x, f, m, image_fit.SnapOptions(rounds=2))
        assert np.isfinite(y).all()


def test_shading_channel_is_normalised_and_ignores_a_bare_mask(shot):
    _, _, out = shot
    s = IL.shading_channel(out.image, out.mask)
    assert s[~out.mask].max() == 0 and abs(s[out.mask].mean()) < 0.05 and s[out.mask].std() > 0.8
    assert np.allclose(IL.shading_channel(out.image * 0.6, out.mask), s, atol=1e-4)  # light strength
    bare = np.repeat(out.mask[..., None].astype(np.float64), 3, -1)
    assert not IL.shading_channel(bare, out.mask).any()
    cfg = IL.ImageLvdConfig(res=96, shading=True)
    assert IL.network_input(out.mask, None, cfg).shape == (2, 96, 96)
    assert IL.network_input(out.mask, out.image, IL.ImageLvdConfig(res=96)).shape == (1, 96, 96)


def test_warm_start_into_a_shading_model_predicts_as_the_old_one(tmp_path):
    from meshreg.methods.lvd.train import warm_start
    from meshreg.weights import save_weights

    torch.manual_seed(0)
    rest = body.rest_vertices()
    cfg = IL.ImageLvdConfig(res=32, channels=8, hidden=16)
    old = IL.ImageLVD(rest, cfg).eval()
    save_weights(tmp_path / "old.safetensors", old.state_dict(), {"model_config": cfg.as_dict()})
    new = IL.ImageLVD(rest, IL.ImageLvdConfig(**{**cfg.as_dict(), "shading": True})).eval()
    warm_start(new, tmp_path / "old.safetensors")
    assert np.allclose(IL.reference_prediction(new), IL.reference_prediction(old), atol=1e-6)
    from meshreg.errors import MeshregError

    with pytest.raises(MeshregError, match="this model's"):
        warm_start(IL.ImageLVD(rest, IL.ImageLvdConfig(res=32, channels=16, hidden=16)), tmp_path / "old.safetensors")
