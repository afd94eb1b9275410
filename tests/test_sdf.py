"""Neural SDFs (issue 5, first part): analytic fields, network shapes and gradients, a tiny fit,
marching cubes round trip, the CLI."""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from meshreg.errors import MeshregError
from meshreg.sdf import FittedSdf, FourierMLP, Siren, SdfOptions, extract_mesh, fit_sdf, make_field, semi_axes


def test_metaball_field_at_known_points():
    """The seed's potential sum s / |m - p|^g: one ball of size s at distance d gives s / d^g."""
    from meshreg.synth import metaball_field

    c, s = np.array([[0.0, 0.0, 0.0]]), np.array([0.02])
    p = np.array([[0.1, 0.0, 0.0], [0.0, 0.2, 0.0]])
    assert np.allclose(metaball_field(p, c, s, goo=2.0), [0.02 / 0.01, 0.02 / 0.04])
    assert np.allclose(metaball_field(p, c, s, goo=1.0), [0.2, 0.1])


@pytest.mark.parametrize("cls", [FourierMLP, Siren])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_field_shapes_and_finite_gradients(cls, dtype):
    m = cls(seed=1).to(dtype)
    x = (torch.rand(17, 3, dtype=dtype) * 2 - 1).requires_grad_(True)
    x.data[0] = 0.0  # the origin, a degenerate input for sin/cos features
    f = m(x)
    assert f.shape == (17, 1) and f.dtype == dtype
    g = torch.autograd.grad(f.sum(), x, create_graph=True)[0]
    g.norm(dim=-1).sum().backward()
    assert torch.isfinite(g).all() and all(torch.isfinite(p.grad).all() for p in m.parameters() if p.grad is not None)
    with pytest.raises(MeshregError):
        make_field("wavelets")


def test_siren_initialisation_bounds():
    m = Siren(hidden=64, w0=30.0)
    assert m.layers[0].weight.abs().max() <= 1 / 3 + 1e-6
    assert m.layers[1].weight.abs().max() <= np.sqrt(6 / 64) / 30 + 1e-6


def _sphere_points(n, radius, centre, rng):
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d * radius + centre, d


def test_tiny_fit_converges_to_a_sphere(rng):
    pts, nrm = _sphere_points(1500, 0.3, np.array([0.1, -0.2, 0.05]), rng)
    field = fit_sdf(pts, nrm, SdfOptions(steps=800))
    assert field.history[-1]["loss"] < field.history[0]["loss"] / 3
    v, _ = extract_mesh(field, 48)
    r = np.linalg.norm(v - [0.1, -0.2, 0.05], axis=1)
    assert abs(r.mean() - 0.3) < 0.01 and r.std() < 0.01
    assert np.abs(field(pts)).mean() < 0.01  # ~0 on the surface, in input units


def test_marching_cubes_round_trip_on_an_analytic_sphere():
    """Extraction alone, on an exact SDF: the sphere comes back at its radius, in the input frame."""

    class Exact(torch.nn.Module):
        def forward(self, x):
            return x.norm(dim=-1, keepdim=True) - 0.5

    field = FittedSdf(Exact(), centre=np.array([10.0, 0.0, 0.0]), scale=2.0, history=[])  # radius 1 in input units
    v, f = extract_mesh(field, 64)
    r = np.linalg.norm(v - [10.0, 0, 0], axis=1)
    assert abs(r.mean() - 1.0) < 0.01 and np.allclose(semi_axes(v), 1.0, atol=0.03)
    import trimesh

    m = trimesh.Trimesh(v, f, process=False)
    assert m.volume > 0 and abs(m.volume - 4 / 3 * np.pi) / (4 / 3 * np.pi) < 0.03  # outward faces
    with pytest.raises(MeshregError):
        extract_mesh(field, 4)


def test_bad_points_are_refused():
    with pytest.raises(MeshregError):
        fit_sdf(np.zeros((5, 3)))
    with pytest.raises(MeshregError):
        fit_sdf(np.zeros((50, 3)))
    with pytest.raises(MeshregError):
        fit_sdf(np.full((50, 3), np.nan))


def _cli(*args):
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1] / "src")}
    return subprocess.run([sys.executable, "-m", "meshreg.cli", *args], capture_output=True, text=True, env=env)


def test_cli_sdf_fit_in_the_input_units(tmp_path, rng):
    from meshreg.scan import load_scan, save_scan

    pts, nrm = _sphere_points(2000, 50.0, np.array([100.0, 0.0, 20.0]), rng)  # millimetres
    save_scan(tmp_path / "s.ply", pts, normals=nrm)
    before = (tmp_path / "s.ply").read_bytes()
    r = _cli("sdf", "fit", str(tmp_path / "s.ply"), "-o", str(tmp_path / "m.obj"), "--resolution", "48", "-q")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "s.ply").read_bytes() == before
    v = load_scan(tmp_path / "m.obj").points
    assert abs(np.linalg.norm(v - [100.0, 0, 20.0], axis=1).mean() - 50.0) < 1.5
    for args, msg in ((["-o", str(tmp_path / "m.xyz")], "-o must end"), (["-o", str(tmp_path / "n.ply"), "--resolution", "4"], "resolution")):
        r = _cli("sdf", "fit", str(tmp_path / "s.ply"), *args)
        assert r.returncode == 2 and msg in r.stderr and len(r.stderr.strip().splitlines()) == 1
