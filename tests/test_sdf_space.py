"""Shape families with known signed distances, the shape-space networks, a tiny auto-decoder and
PointNet space, save/load, and the completion helpers (issue 5)."""
import numpy as np
import pytest
import torch

from meshreg import shape_families as sf
from meshreg.errors import MeshregError
from meshreg.sdf_space import (LatentField, PointNetEncoder, SpaceOptions, decode_mesh, fit_code, load_space, save_space,
                               train_space)


def test_polygon_sdf_of_a_square_at_known_points():
    sq = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1.0]])
    q = np.array([[0, 0], [0.5, 0], [2, 0], [2, 2], [0, -1.0]])
    assert np.allclose(sf.polygon_sdf(q, sq), [-1, -0.5, 1, np.sqrt(2), 0])


def test_bezier_curve_is_closed_smooth_and_its_normals_point_out():
    c = sf.bezier_curve(3, samples=200)
    seg = np.linalg.norm(np.diff(np.vstack([c, c[:1]]), axis=0), axis=1)
    assert seg.max() < 5 * np.median(seg)  # closed: no jump back to the start
    n = sf.polyline_normals(c)
    assert (sf.polygon_sdf(c + 0.01 * n, c) > 0).all() and (sf.polygon_sdf(c - 0.01 * n, c) < 0).all()
    assert sf.polygon_sdf(np.zeros((1, 2)), c)[0] < -0.3  # star-shaped about the origin


@pytest.mark.parametrize("dim", [2, 3])
def test_blob_points_lie_on_their_radius_function_with_outward_normals(dim):
    p, n, radius = sf.blob(7, dim, 500)
    r = np.linalg.norm(p, axis=1)
    assert np.allclose(r, radius(p / r[:, None]))
    assert (np.einsum("nd,nd->n", p, n) > 0).all() and np.allclose(np.linalg.norm(n, axis=1), 1)


def test_sdf_samples_of_a_sphere_match_its_distance():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(40000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    x, s = sf.sdf_samples(0.5 * d, d, 3000, rng, box=1.0)
    assert np.abs(s - (np.linalg.norm(x, axis=1) - 0.5)).max() < 0.02


def test_family_dataset_shapes_and_refusals():
    data = sf.family_dataset("bezier", 3, n_surface=64, n_samples=256, n_dense=400)
    assert data["surface"].shape == (3, 64, 2) and data["samples"].shape == (3, 256, 2) and data["distances"].shape == (3, 256)
    with pytest.raises(MeshregError):
        sf.family_dataset("teapots", 3)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_networks_shapes_and_finite_gradients(dtype):
    dec, enc = LatentField(3, 8, 32, 4).to(dtype), PointNetEncoder(3, 8).to(dtype)
    pts = torch.zeros(2, 50, 3, dtype=dtype, requires_grad=True)  # degenerate: all points at one place
    z = enc(pts)
    assert z.shape == (2, 8)
    x = torch.rand(2 * 10, 3, dtype=dtype)
    f = dec(z.repeat_interleave(10, 0), x)
    assert f.shape == (20,) and f.dtype == dtype
    f.sum().backward()
    assert torch.isfinite(pts.grad).all() and all(torch.isfinite(p.grad).all() for p in [*dec.parameters(), *enc.parameters()])


@pytest.fixture(scope="module")
def circles():
    """Circles of radius 0.2-0.6 (2D), exact signed distances."""
    rng = np.random.default_rng(0)
    radii = np.linspace(0.2, 0.6, 8)
    ang = rng.uniform(0, 2 * np.pi, (8, 256))
    dirs = np.stack([np.cos(ang), np.sin(ang)], -1)
    x = rng.uniform(-0.8, 0.8, (8, 2048, 2))
    return radii, radii[:, None, None] * dirs, dirs, x, np.linalg.norm(x, axis=-1) - radii[:, None]


@pytest.mark.parametrize("encoder", ["autodecoder", "pointnet"])
def test_a_tiny_space_learns_circles_and_round_trips(encoder, circles, tmp_path):
    radii, surf, nrm, x, d = circles
    opts = SpaceOptions(encoder=encoder, latent=4, hidden=64, layers=4, steps=400, shapes_per_step=8, points_per_step=256, lr=2e-3)
    space = train_space(surf, nrm, x, d, opts, family="circles")
    assert space.history[-1]["loss"] < space.history[0]["loss"] / 4
    contour, _ = decode_mesh(space, space.codes[2], 64)
    assert abs(np.linalg.norm(contour, axis=1).mean() - radii[2]) < 0.03
    # a new circle (r = 0.45) through test-time optimisation (auto-decoder) or the encoder
    rng = np.random.default_rng(1)
    xn = rng.uniform(-0.8, 0.8, (2048, 2))
    z = fit_code(space, xn, np.linalg.norm(xn, axis=1) - 0.45, steps=200) if encoder == "autodecoder" else \
        space.encode(0.45 * nrm[0])
    contour, _ = decode_mesh(space, z, 64)
    assert abs(np.linalg.norm(contour, axis=1).mean() - 0.45) < 0.04
    save_space(space, tmp_path / "s.safetensors")
    back = load_space(tmp_path / "s.safetensors")
    assert np.allclose(back.sdf(back.codes[2], xn[:10]), space.sdf(space.codes[2], xn[:10]), atol=1e-6)
    if encoder == "pointnet":
        assert torch.allclose(back.encode(surf[1]), space.encode(surf[1]), atol=1e-6)


def test_bad_space_files_are_refused(tmp_path):
    from meshreg.weights import save_weights

    save_weights(tmp_path / "w.safetensors", {"a": torch.zeros(2)}, {"kind": "lvd"})
    with pytest.raises(MeshregError, match="not a meshreg shape space"):
        load_space(tmp_path / "w.safetensors")
    with pytest.raises(MeshregError):
        load_space(tmp_path / "missing.safetensors")
    with pytest.raises(MeshregError):
        train_space(np.zeros((2, 5, 3)), np.zeros((2, 5, 3)), np.zeros((2, 5, 3)), np.zeros((2, 5)), SpaceOptions(encoder="vae"))


def test_merge_adds_completion_points_only_where_the_scan_has_none():
    from meshreg.completion import merge
    from meshreg.synth import ellipsoid

    v, f = ellipsoid((0.3, 0.3, 0.3))
    rng = np.random.default_rng(0)
    d = rng.normal(size=(20000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    front = d[d[:, 1] < 0] * 0.3  # half a sphere seen
    pts, nrm, k = merge(front, -front, v, f, gap=0.03)
    assert k > 0 and np.allclose(pts[: len(front)], front)
    assert (pts[len(front):, 1] > -0.05).all()  # the additions fill the unseen half


def _cli(*args):
    import os
    import subprocess
    import sys
    from pathlib import Path

    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1] / "src")}
    return subprocess.run([sys.executable, "-m", "meshreg.cli", *args], capture_output=True, text=True, env=env)


def test_cli_sdf_space_writes_a_space_its_card_and_figure(tmp_path):
    import json

    out = tmp_path / "blobs.safetensors"
    r = _cli("sdf", "space", str(out), "--family", "blob2d", "--shapes", "6", "--steps", "60", "--held-out", "1",
             "--figure", str(tmp_path / "interp.png"), "-q")
    assert r.returncode == 0, r.stderr
    card = json.loads((tmp_path / "blobs.card.json").read_text())
    assert card["family"] == "blob2d" and card["measured"]["shapes"] == 6 and "optimisation" in card["measured"]["held_out_chamfer"]
    assert load_space(out).codes.shape == (6, 32)
    assert (tmp_path / "interp.png").read_bytes()[:4] == b"\x89PNG"
    for args, msg in ((["--family", "teapots"], "unknown family"), (["--shapes", "1"], "--shapes"),
                      (["--figure", str(tmp_path / "f.jpg")], "--figure")):
        r = _cli("sdf", "space", str(tmp_path / "bad.safetensors"), *args)
        assert r.returncode == 2 and msg in r.stderr and len(r.stderr.strip().splitlines()) == 1
        assert not (tmp_path / "bad.safetensors").exists()
    r = _cli("sdf", "space", str(tmp_path / "bad.pt"))
    assert r.returncode == 2 and ".safetensors" in r.stderr


@pytest.mark.slow
def test_cli_sdf_bench_quick(tmp_path):
    import json

    r = _cli("sdf", "bench", "--quick", "--json", str(tmp_path / "b.json"))
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "b.json").read_text())
    assert all(res["targets"].values()), res["targets"]
