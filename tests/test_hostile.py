"""Hostile inputs through the CLI (exit 2, one line, nothing written, input untouched),
fuzzed loaders, safe weights, determinism and --max-seconds."""
import io
import json
import os
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import numpy as np
import pytest
import torch

from meshreg.cli import main
from meshreg.errors import MeshregError
from meshreg.scan import load_scan, save_scan


def _cli(args):
    err, out = io.StringIO(), io.StringIO()
    with redirect_stderr(err), redirect_stdout(out):
        rc = main(args)
    return rc, err.getvalue()


def _body_points(rng, n=3000, scale=1.0):
    """A crude standing-body point set, 1.7 m tall, times ``scale``."""
    z = rng.uniform(0, 1.7, n)
    a = rng.uniform(0, 2 * np.pi, n)
    r = 0.12 + 0.05 * np.sin(z * 3)
    return np.c_[r * np.cos(a), 0.7 * r * np.sin(a), z] * scale


def _hostile_files(tmp: Path, rng) -> dict:
    """name -> path of a file that `meshreg register` must refuse."""
    files = {}

    def put(name, data):
        p = tmp / name
        p.write_bytes(data if isinstance(data, bytes) else data.encode())
        files[name] = p

    put("empty.ply", b"")
    put("random.glb", bytes(rng.integers(0, 256, 2048, dtype=np.uint8)))
    put("random.stl", bytes(rng.integers(0, 256, 2048, dtype=np.uint8)))
    put("random.npz", bytes(rng.integers(0, 256, 2048, dtype=np.uint8)))
    good = tmp / "good.ply"
    save_scan(good, _body_points(rng))
    put("truncated.ply", good.read_bytes()[: len(good.read_bytes()) // 3])
    put("ply_named.obj", good.read_bytes())  # wrong extension
    put("one_point.xyz", "0 0 0\n")
    put("collinear.xyz", "\n".join(f"{t} {2 * t} {3 * t}" for t in range(500)))
    put("identical.xyz", "\n".join(["0.5 0.5 0.5"] * 500))
    put("nan.xyz", "\n".join([f"{x} {y} {z}" for x, y, z in _body_points(rng, 500)] + ["nan 0 0"]))
    put("inf.csv", "\n".join([f"{x},{y},{z}" for x, y, z in _body_points(rng, 500)] + ["0,inf,0"]))
    put("missing_vertices.obj", "".join(f"v {x} {y} {z}\n" for x, y, z in _body_points(rng, 200)) + "f 1 2 999\n")
    put("km.xyz", "\n".join(f"{x} {y} {z}" for x, y, z in _body_points(rng, 500, 1e-3)))  # a body in km
    put("micrometres.xyz", "\n".join(f"{x} {y} {z}" for x, y, z in _body_points(rng, 500, 1e6)))
    put("all_degenerate.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 1 1\nf 2 2 2\n")
    return files


def test_hostile_scans_exit_2_one_line_nothing_written(tmp_path, rng):
    files = _hostile_files(tmp_path, rng)
    answers = {}
    for name, path in sorted(files.items()):
        before = path.read_bytes()
        out = tmp_path / f"out_{name}.ply"
        rc, err = _cli(["register", str(path), "-o", str(out), "--report", str(tmp_path / f"r_{name}.json"), "-q"])
        answers[name] = err.strip()
        assert rc == 2, (name, rc, err)
        assert err.count("\n") == 1 and err.startswith("meshreg: error:"), (name, err)
        assert "Traceback" not in err
        assert not out.exists() and not (tmp_path / f"r_{name}.json").exists(), name
        assert path.read_bytes() == before, name
    assert not list(tmp_path.glob("*.tmp*")), "a temporary file was left behind"


def test_hostile_options_and_side_files(tmp_path, rng):
    scan = tmp_path / "scan.ply"
    save_scan(scan, _body_points(rng))
    bad_tmpl = tmp_path / "tmpl.obj"
    bad_tmpl.write_bytes(bytes(rng.integers(0, 256, 1000, dtype=np.uint8)))
    lm = tmp_path / "lm.json"
    lm.write_text("{not json")
    cases = {
        "missing template": ["--template", str(tmp_path / "none.obj")],
        "corrupted template": ["--template", str(bad_tmpl)],
        "landmarks not JSON": ["--landmarks", str(lm)],
        "negative budget": ["--max-seconds", "-3"],
        "out is in": ["-o", str(scan)],
        "bad out ext": ["-o", str(tmp_path / "x.docx")],
        "camera eye not three numbers": ["--camera-eye", "1,2"],
        "camera eye not finite": ["--camera-eye", "nan,0,1"],
        "camera eye among the points": ["--camera-eye", "0,0.1,0.8"],
    }
    for name, extra in cases.items():
        args = ["register", str(scan), "-o", str(tmp_path / "o.ply"), "-q"] + extra
        if extra[0] == "-o":
            args = ["register", str(scan), "-q"] + extra
        before = scan.read_bytes()
        rc, err = _cli(args)
        assert rc == 2 and err.count("\n") == 1 and err.startswith("meshreg: error:"), (name, rc, err)
        assert scan.read_bytes() == before, name
        assert not (tmp_path / "o.ply").exists(), name


def test_synth_refuses_bad_options(tmp_path):
    """`meshreg synth` with too few points or a negative count or size: exit 2, one line, nothing written."""
    for extra in (["--points", "0"], ["--kind", "booth", "--points", "-5"], ["--stray", "-1"], ["--landmarks", "-2"],
                  ["--noise-mm", "-1"], ["--noise-mm", "nan"], ["--offset", "-0.5"], ["--pose", "dancing"], ["--pose", "1.5"]):
        out = tmp_path / "out"
        rc, err = _cli(["synth", str(out)] + extra)
        assert rc == 2 and err.count("\n") == 1 and err.startswith("meshreg: error:"), (extra, rc, err)
        assert not out.exists(), extra


def test_degenerate_and_nonmanifold_faces_are_fixed(tmp_path):
    """Collapsed faces are dropped and a non-manifold fin is accepted: registration runs."""
    import trimesh

    from meshreg import Template, register
    from meshreg.scan import Scan

    s = trimesh.creation.icosphere(subdivisions=3)
    v, f = np.asarray(s.vertices) * [0.29, 0.12, 0.12], np.asarray(s.faces, np.int64)
    dense = s.subdivide()
    dv, df = np.asarray(dense.vertices) * [0.3, 0.12, 0.13], np.asarray(dense.faces)
    fin = np.array([[df[0, 0], df[0, 1], len(dv)]])  # a third face on one edge: non-manifold
    dv = np.vstack([dv, dv[df[0, 0]] + [0, 0, 0.001]])
    df = np.vstack([df, fin, [[1, 1, 1], [2, 3, 2]]])  # and two collapsed faces
    reg = register(Scan(points=dv, faces=df), template=Template(v, f, "e"), units="m")
    assert np.isfinite(reg.vertices).all() and reg.vertices.shape == v.shape


def test_twenty_components_do_not_crash(rng):
    from meshreg import Template, register
    from meshreg.scan import Scan
    from meshreg.synth import ellipsoid

    blobs = [rng.normal(size=(300, 3)) * 0.02 + rng.uniform(-1, 1, 3) for _ in range(20)]
    v, f = ellipsoid()
    reg = register(Scan(points=np.vstack(blobs)), template=Template(v, f, "e"), units="m")
    assert np.isfinite(reg.vertices).all()


# ---------------------------------------------------------------- fuzzing

FUZZ_EXAMPLES = int(os.environ.get("MESHREG_FUZZ_EXAMPLES", "40"))


def _seed_files(tmp: Path) -> dict:
    rng = np.random.default_rng(3)
    import trimesh

    pts = _body_points(rng, 400)
    m = trimesh.creation.icosphere(subdivisions=1)
    out = {}
    for ext in (".ply", ".xyz", ".csv", ".npy", ".npz"):
        p = tmp / f"p{ext}"
        save_scan(p, pts, normals=pts / np.linalg.norm(pts, axis=1, keepdims=True))
        out[ext] = p.read_bytes()
    for ext in (".obj", ".off", ".stl", ".glb", ".ply"):
        p = tmp / f"m{ext}"
        save_scan(p, np.asarray(m.vertices), faces=np.asarray(m.faces))
        out["mesh" + ext] = p.read_bytes()
    return out


@pytest.mark.parametrize("kind", [".ply", ".xyz", ".csv", ".npy", ".npz", "mesh.obj", "mesh.off", "mesh.stl", "mesh.glb", "mesh.ply"])
def test_fuzz_loaders(tmp_path, kind):
    """Mutated valid files: every loader returns a valid Scan or raises MeshregError, nothing else."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    seed = _seed_files(tmp_path)[kind]
    ext = "." + kind.split(".")[-1]

    mutation = st.lists(st.tuples(st.sampled_from(["flip", "cut", "insert", "dup"]), st.integers(0, 10**9), st.binary(min_size=1, max_size=16)),
                        min_size=1, max_size=6)

    @settings(max_examples=FUZZ_EXAMPLES, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(mutation)
    def run(muts):
        data = bytearray(seed)
        for op, pos, blob in muts:
            k = pos % max(len(data), 1)
            if op == "flip" and data:
                data[k] ^= blob[0] or 1
            elif op == "cut":
                del data[k:]
            elif op == "insert":
                data[k:k] = blob
            elif op == "dup":
                data[k:k] = data[k : k + 64]
        p = tmp_path / f"fuzz{ext}"
        p.write_bytes(bytes(data))
        try:
            scan = load_scan(p)
        except MeshregError as exc:
            assert "\n" not in str(exc)
            return
        assert scan.points.ndim == 2 and scan.points.shape[1] == 3 and np.isfinite(scan.points).all()

    run()


# ---------------------------------------------------------------- weights

def test_weights_round_trip_and_tamper(tmp_path):
    from meshreg.weights import card_path, load_weights, save_weights

    w = {"a": torch.arange(12, dtype=torch.float32).reshape(3, 4), "b": torch.ones(5, dtype=torch.float64)}
    p = tmp_path / "m.safetensors"
    card = save_weights(p, w, {"name": "test"})
    got, c2 = load_weights(p)
    assert torch.equal(got["a"], w["a"]) and torch.equal(got["b"], w["b"]) and c2["sha256"] == card["sha256"]
    data = bytearray(p.read_bytes())
    data[-1] ^= 0xFF
    p.write_bytes(bytes(data))
    with pytest.raises(MeshregError, match="does not match its model card"):
        load_weights(p)
    card_path(p).unlink()
    with pytest.raises(MeshregError, match="no model card"):
        load_weights(p)
    for bad in ("m.pt", "m.pkl", "missing.safetensors"):
        with pytest.raises(MeshregError):
            load_weights(tmp_path / bad)


# ---------------------------------------------------------------- determinism and budgets

def test_register_is_bit_identical_run_to_run(tmp_path):
    """Same scan, same seed: identical output, also between the first (cold caches) and later runs."""
    from meshreg import register
    from meshreg.synth import SynthOptions, body_case

    case = body_case(5, SynthOptions(kind="points", n_points=20_000))
    a = register(case.scan, seed=0)
    b = register(case.scan, seed=0)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.correspondences, b.correspondences)


def test_max_seconds_stops_cleanly(tmp_path, rng):
    scan = tmp_path / "scan.ply"
    save_scan(scan, _body_points(rng, 5000))
    out = tmp_path / "o.ply"
    rc, err = _cli(["register", str(scan), "-o", str(out), "--max-seconds", "0.05", "-q"])
    assert rc == 2 and "--max-seconds" in err and err.count("\n") == 1
    assert not out.exists()


@pytest.mark.slow
def test_five_million_points_within_4gb(tmp_path):
    """A 5M-point scan is thinned automatically; the whole CLI process stays under 4 GB."""
    import resource
    import subprocess
    import sys

    from meshreg.synth import SynthOptions, body_case

    case = body_case(21, SynthOptions(kind="points", n_points=5_000_000))
    scan = tmp_path / "big.ply"
    save_scan(scan, case.scan.points, case.scan.normals)
    out = tmp_path / "fit.ply"
    subprocess.run([sys.executable, "-m", "meshreg.cli", "register", str(scan), "-o", str(out), "-q"], check=True)
    peak_gb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024**2
    assert peak_gb < 4.0, peak_gb
    import trimesh

    fit = np.asarray(trimesh.load(out, process=False).vertices)
    assert np.linalg.norm(fit - case.gt, axis=1).mean() < 0.012
