"""Single-image LVD (issue 9): hourglass and head shapes and gradients, the training sample, one
training step, the shipped weights, and ``meshreg image`` end to end with its refusals."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from meshreg.methods.lvd import image as IL

DTYPES = [torch.float32, torch.float64]


@pytest.mark.parametrize("dtype", DTYPES)
def test_hourglass_encoder_and_head_shapes_and_gradients(dtype):
    cfg = IL.ImageLvdConfig(res=32, channels=8, stacks=2, depth=3, hidden=16)
    rest = np.random.default_rng(0).normal(size=(50, 3))
    model = IL.ImageLVD(rest, cfg).to(dtype)
    mask = torch.zeros(2, 1, 32, 32, dtype=dtype)  # degenerate input: an empty mask
    maps = model.encoder(mask)
    assert [tuple(m.shape[1:]) for m in maps] == [(1, 32, 32)] + [(8, 16, 16)] * 3
    q = (torch.rand(2, 7, 3, dtype=dtype) * 2 - 1).requires_grad_(True)
    vid = torch.randint(0, 50, (2, 7))
    step = model.step(maps, q, vid)
    assert step.shape == (2, 7, 3) and (step.norm(dim=-1) <= cfg.clip + 1e-6).all()
    step.pow(2).sum().backward()
    assert torch.isfinite(q.grad).all() and all(p.grad is None or torch.isfinite(p.grad).all() for p in model.parameters())


def test_pixel_features_sample_the_projection():
    m = torch.zeros(1, 1, 8, 8)
    m[0, 0, 1, 6] = 1.0  # row 1 (near the top), column 6 (right)
    u, v = (6.5 / 8) * 2 - 1, 1 - (1.5 / 8) * 2
    f = IL.sample_pixel_features([m], torch.tensor([[[u, v, 0.3], [-u, -v, 0.0]]]))
    assert torch.allclose(f[0, :, 0], torch.tensor([1.0, 0.0]))


def test_training_sample_truth_matches_the_rendered_mask():
    from meshreg import body
    from meshreg.image_render import framing_camera, render

    v, f = body.rest_vertices(), body.faces()
    cfg = IL.ImageLvdConfig(res=64)
    cam = framing_camera(v, (64, 64), yaw=40.0, fill=cfg.fill)
    gt = IL.normalised_truth(v, cam)
    out = render(v, f, cam)
    col = np.clip(((gt[:, 0] + 1) / 2 * 64).astype(int), 0, 63)
    row = np.clip(((1 - gt[:, 1]) / 2 * 64).astype(int), 0, 63)
    from scipy import ndimage

    assert ndimage.binary_dilation(out.mask, iterations=2)[row, col].all()
    assert abs(np.ptp(gt[:, 1]) - 2 * cfg.fill) < 1e-9  # the framing: the body spans 2 * fill in v
    mask, q, vid, step = IL.make_image_sample(v, f, cfg, np.random.default_rng(3), 64)
    assert mask.shape == (1, 64, 64) and q.shape == (64, 3) and (np.linalg.norm(step, axis=1) <= cfg.clip + 1e-6).all()


def test_one_training_step_lowers_the_loss_on_a_tiny_set():
    from meshreg import body
    from meshreg.methods.lvd.data import BodyPool

    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    cfg = IL.ImageLvdConfig(res=32, channels=8, hidden=32)
    pool = BodyPool(2, rng, batch=2)
    batch = IL.make_image_batch(pool, cfg, rng, 2, 256)
    model = IL.ImageLVD(body.rest_vertices(), cfg)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(5):
        loss = (model.step(model.encoder(batch[0]), batch[1], batch[2]) - batch[3]).abs().sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0]


def test_shipped_weights_reproduce_their_recorded_prediction():
    from meshreg import image_infer
    from meshreg.weights import load_card

    model = image_infer.load_model()
    card = load_card(image_infer.MODEL)
    assert np.allclose(IL.reference_prediction(model), np.array(card["check"]["values"]), atol=1e-4)


def _cli(*args):
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1] / "src")}
    return subprocess.run([sys.executable, "-m", "meshreg.cli", *args], capture_output=True, text=True, env=env)


def test_cli_image_end_to_end_and_refusals(tmp_path):
    from PIL import Image

    from meshreg import body
    from meshreg.image_render import framing_camera, render
    from meshreg.scan import load_scan

    v, f = body.rest_vertices(), body.faces()
    out = render(v, f, framing_camera(v, (200, 150), yaw=20.0, fill=0.7))
    Image.fromarray(out.mask.astype(np.uint8) * 255).save(tmp_path / "mask.png")
    Image.fromarray((out.image * 255).astype(np.uint8)).save(tmp_path / "photo.png")
    before = (tmp_path / "mask.png").read_bytes()
    r = _cli("image", str(tmp_path / "mask.png"), "-o", str(tmp_path / "body.ply"), "--report", str(tmp_path / "r.json"))
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "mask.png").read_bytes() == before
    mesh = load_scan(tmp_path / "body.ply")
    assert mesh.is_mesh and mesh.points.shape == (len(v), 3)
    assert (tmp_path / "body_overlay.png").exists()
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["mask_iou"] > 0.6 and rep["iterations"] >= 1 and rep["snapped"]
    assert rep["mask_iou"] > rep["mask_iou_lvd"]  # the silhouette snap moved the mesh onto the mask
    r = _cli("image", str(tmp_path / "photo.png"), "--mask", str(tmp_path / "mask.png"), "-o", str(tmp_path / "b2.obj"),
             "--no-snap", "--report", str(tmp_path / "r2.json"))
    assert r.returncode == 0, r.stderr
    rep = json.loads((tmp_path / "r2.json").read_text())
    assert not rep["snapped"] and rep["mask_iou"] == rep["mask_iou_lvd"]
    Image.fromarray(np.zeros((50, 50), np.uint8)).save(tmp_path / "empty.png")
    (tmp_path / "junk.png").write_bytes(b"not an image")
    for args, msg in (([str(tmp_path / "photo.png"), "-o", str(tmp_path / "x.ply")], "needs --mask"),
                      ([str(tmp_path / "empty.png"), "-o", str(tmp_path / "x.ply")], "empty"),
                      ([str(tmp_path / "junk.png"), "-o", str(tmp_path / "x.ply")], "not a readable image"),
                      ([str(tmp_path / "nope.png"), "-o", str(tmp_path / "x.ply")], "no such file"),
                      ([str(tmp_path / "mask.png"), "-o", str(tmp_path / "x.txt")], "mesh output must end")):
        r = _cli("image", *args)
        assert r.returncode == 2 and msg in r.stderr and len(r.stderr.strip().splitlines()) == 1, (args, r.stderr)
    assert not (tmp_path / "x.ply").exists() and not (tmp_path / "x_overlay.png").exists()
