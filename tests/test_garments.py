"""Synthetic garments with ground truth, skinning transfer and re-posing, garment registration and
its CLI (issue 4)."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from meshreg import garments as G
from meshreg.errors import MeshregError
from meshreg.garment_reg import correspondence_error_mm, inside_fraction, register_garment, repose_garment


@pytest.fixture(scope="module")
def made():
    return {k: G.make_garment(k, 11) for k in G.TYPES}


@pytest.mark.parametrize("kind", G.TYPES)
def test_ground_truth_lies_on_the_body_and_the_garment_outside_it(made, kind):
    g = made[kind]
    _, _, cp = G.closest_surface_point(g.body_vertices, g.body_faces, g.gt)
    assert np.abs(np.linalg.norm(cp - g.gt, axis=1)).max() < 1e-6  # on the body surface
    d = np.linalg.norm(g.vertices - g.gt, axis=1)
    limit = 0.06 + 0.025 if kind != "dress" else 0.25  # offset + drape; the dress bridges the legs
    assert d.max() < limit and np.median(d) > G.OFFSET_RANGE[0]
    assert inside_fraction(g.vertices, g.body_vertices, g.body_faces) < 0.01
    assert len(g.faces) > 500 and g.faces.max() < len(g.vertices)


def test_offset_garments_have_their_own_topology(made):
    g = made["tshirt"]
    assert len(g.vertices) != G.region_mask(G.REGIONS["tshirt"]).sum()


def test_unknown_type_is_refused():
    with pytest.raises(MeshregError, match="unknown garment type"):
        G.make_garment("hat", 0)


def test_skinning_transfer_reproduces_the_body_weights_on_a_coinciding_garment(made):
    from meshreg.skinning import body_weights

    g = made["trousers"]
    reg = register_garment(g.body_vertices, g.body_faces, g.body_vertices, g.body_faces, "closest")
    assert np.abs(reg.weights - body_weights()).max() < 1e-6


def test_reposing_the_body_itself_matches_anny(made):
    from meshreg.skinning import body_weights, bone_transforms, repose

    g = made["tshirt"]
    target = g.params.reposed("tpose")
    moved = repose(g.body_vertices, body_weights(), bone_transforms(g.params), bone_transforms(target))
    assert np.abs(moved - target.vertices(canonical=True)).max() < 1e-9


def test_closest_point_transfer_is_accurate_on_fitted_garments_and_reposed_garments_stay_outside(made):
    g = made["jumpsuit"]
    reg = register_garment(g.vertices, g.faces, g.body_vertices, g.body_faces, "closest")
    assert correspondence_error_mm(reg, g).mean() < 15
    target = g.params.reposed("tpose")
    posed = repose_garment(g.vertices, reg, g.params, target)
    assert inside_fraction(posed, target.vertices(canonical=True), g.body_faces) < 0.02


def _cli(*args):
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1] / "src")}
    return subprocess.run([sys.executable, "-m", "meshreg.cli", *args], capture_output=True, text=True, env=env)


def test_cli_garment_synth_register_repose_and_refusals(tmp_path):
    r = _cli("garment", "synth", str(tmp_path / "g"), "--type", "trousers", "--seed", "4")
    assert r.returncode == 0, r.stderr
    garment, body = tmp_path / "g" / "garment.ply", tmp_path / "g" / "body.ply"
    before = garment.read_bytes()
    r = _cli("garment", "register", str(garment), str(body), "-o", str(tmp_path / "reg.npz"), "--registered", str(tmp_path / "on.ply"))
    assert r.returncode == 0, r.stderr
    assert garment.read_bytes() == before
    from meshreg.scan import load_scan

    on = load_scan(tmp_path / "on.ply").points
    gt = np.load(tmp_path / "g" / "gt.npy")
    assert np.linalg.norm(on - gt, axis=1).mean() < 0.015
    r = _cli("garment", "repose", str(tmp_path / "reg.npz"), "--pose", "tpose", "-o", str(tmp_path / "t"))
    assert r.returncode == 0, r.stderr
    posed = load_scan(tmp_path / "t" / "garment.ply")
    assert posed.is_mesh and len(posed.points) == len(load_scan(garment).points)
    for args, msg in ((["register", str(garment), str(garment), "-o", str(tmp_path / "x.npz")], "Anny's topology"),
                      (["register", str(garment), str(body), "-o", str(tmp_path / "x.json")], "-o must end in .npz"),
                      (["register", str(garment), str(body), "-o", str(tmp_path / "x.npz"), "--method", "magic"], "unknown garment method"),
                      (["repose", str(tmp_path / "g" / "meta.json"), "--pose", "tpose", "-o", str(tmp_path / "y")], "not a garment registration"),
                      (["synth", str(tmp_path / "z"), "--type", "hat"], "unknown garment type")):
        r = _cli("garment", *args)
        assert r.returncode == 2 and msg in r.stderr and len(r.stderr.strip().splitlines()) == 1, (args, r.stderr)
    assert not (tmp_path / "x.npz").exists() and not (tmp_path / "y").exists() and not (tmp_path / "z").exists()


@pytest.mark.slow
def test_cli_garment_bench_quick(tmp_path):
    r = _cli("garment", "bench", "--quick", "--json", str(tmp_path / "b.json"))
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "b.json").read_text())
    assert set(res["types"]) == set(G.TYPES)
    assert all({"gcn_mm", "closest_point_mm", "nicp_mm", "penetration"} <= set(v) for v in res["types"].values())
