"""I/O round trips for every format, and the corpus of bad inputs."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from meshreg import MeshregError, load_scan
from meshreg.scan import save_scan


def _mesh():
    m = trimesh.creation.icosphere(subdivisions=3)
    return np.asarray(m.vertices) * 0.8, np.asarray(m.faces, np.int64)


@pytest.mark.parametrize("ext", [".obj", ".ply", ".off", ".stl", ".glb"])
def test_mesh_round_trip(tmp_path, ext):
    v, f = _mesh()
    p = tmp_path / f"m{ext}"
    save_scan(p, v, faces=f)
    s = load_scan(p)
    assert s.is_mesh
    if ext == ".stl":  # STL stores triangle soups: compare surfaces
        assert np.allclose(np.sort(s.points.round(5), axis=0)[[0, -1]], np.sort(v.round(5), axis=0)[[0, -1]], atol=1e-5)
    else:
        np.testing.assert_allclose(s.points, v, atol=1e-5)
        assert len(s.faces) == len(f)


def test_ply_reader_matches_trimesh(tmp_path, rng):
    """meshreg's binary PLY reader (:mod:`meshreg.ply`) returns what trimesh's does, on clouds and meshes with
    extra properties, float64 coordinates and colours; files outside its layout go to trimesh (None)."""
    from meshreg.ply import read_ply
    from meshreg.scan import _read_trimesh

    v, f = _mesh()
    pts = rng.normal(size=(300, 3))
    colours = rng.integers(0, 255, size=(300, 4), dtype=np.uint8)
    files = {"mesh": trimesh.Trimesh(v, f, process=False),
             "mesh64": trimesh.Trimesh(v, f, vertex_colors=rng.integers(0, 255, (len(v), 4), dtype=np.uint8), process=False),
             "cloud": trimesh.PointCloud(pts, colors=colours)}
    for name, geom in files.items():
        p = tmp_path / f"{name}.ply"
        p.write_bytes(geom.export(file_type="ply", vertex_normal=False) if name != "cloud" else geom.export(file_type="ply"))
    cloud = tmp_path / "normals.ply"
    save_scan(cloud, pts, pts / np.linalg.norm(pts, axis=1, keepdims=True))
    for p in sorted(tmp_path.glob("*.ply")):
        ours, theirs = read_ply(p), _read_trimesh(p, ".ply")
        assert ours is not None, p.name
        for a, b in zip(ours, theirs):
            assert (a is None) == (b is None), p.name
            if a is not None:
                np.testing.assert_array_equal(a, b)
                assert a.dtype == b.dtype
    # ASCII: meshes, clouds with colours, clouds with normals; the same as trimesh's reading (which rounds to float32)
    normals = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    rows = "".join(" ".join(f"{x:.9g}" for x in r) + "\n" for r in np.hstack([pts, normals]))
    header = "ply\nformat ascii 1.0\nelement vertex 300\n" + "".join(f"property double {c}\n" for c in ("x", "y", "z", "nx", "ny", "nz"))
    (tmp_path / "ascii_normals.ply").write_text(header + "end_header\n" + rows)
    (tmp_path / "ascii_mesh.ply").write_bytes(files["mesh"].export(file_type="ply", encoding="ascii"))
    (tmp_path / "ascii_cloud.ply").write_bytes(files["cloud"].export(file_type="ply", encoding="ascii"))
    for name, want in (("ascii_normals", (pts, normals, None)), ("ascii_mesh", (v, None, f)), ("ascii_cloud", (pts, None, None))):
        p = tmp_path / f"{name}.ply"
        ours, theirs = read_ply(p), _read_trimesh(p, ".ply")  # trimesh's path too: where read_ply declines, it reads the file
        assert ours is not None, name
        for a, b, w in zip(ours, theirs, want):
            assert (a is None) == (b is None) == (w is None), name
            if a is not None:
                assert a.dtype == b.dtype
                np.testing.assert_allclose(a, w, atol=1e-6)
                np.testing.assert_allclose(b, w, atol=1e-6)
    quads = tmp_path / "quads.ply"  # polygons: trimesh's to read
    quads.write_text("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
                     "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n")
    assert read_ply(quads) is None
    assert load_scan(quads).faces.shape == (2, 3)
    truncated = tmp_path / "cut.ply"
    truncated.write_bytes((tmp_path / "mesh.ply").read_bytes()[:-7])
    assert read_ply(truncated) is None
    with pytest.raises(MeshregError):
        load_scan(truncated)


@pytest.mark.parametrize("ext", [".ply", ".xyz", ".txt", ".npy", ".npz"])
@pytest.mark.parametrize("with_normals", [False, True])
def test_point_round_trip(tmp_path, ext, with_normals, rng):
    pts = rng.normal(size=(500, 3))
    nrm = pts / np.linalg.norm(pts, axis=1, keepdims=True) if with_normals else None
    p = tmp_path / f"p{ext}"
    save_scan(p, pts, nrm)
    s = load_scan(p)
    assert not s.is_mesh
    np.testing.assert_allclose(s.points, pts, atol=1e-5)
    if with_normals:
        assert s.normals is not None
        np.testing.assert_allclose(s.normals, nrm, atol=1e-5)
    else:
        assert s.normals is None


@pytest.mark.parametrize("ext,delim", [(".csv", ","), (".xyz", " ")])
def test_text_with_a_header_row(tmp_path, ext, delim, rng):
    """A header line naming the columns (after comments or blank lines) is skipped, not an error."""
    pts = rng.normal(size=(300, 3))
    body = "\n".join(delim.join(f"{c:.6f}" for c in row) for row in pts)
    p = _write(tmp_path, f"h{ext}", f"# exported\n\n{delim.join('xyz')}\n{body}\n")
    np.testing.assert_allclose(load_scan(p).points, pts, atol=1e-6)


@pytest.mark.parametrize("layout", ["pts", "cloudcompare", "colours", "semicolons", "normals"])
def test_text_layouts_of_scanners(tmp_path, layout, rng):
    """The text layouts scanners and tools write: a PTS file (its point count first, then x y z intensity r g b), CloudCompare's
    x y z r g b nx ny nz, colours in [0, 1] where normals would be, semicolons; normals only where the columns are unit vectors."""
    pts = rng.normal(size=(300, 3))
    nrm = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    rgb = rng.integers(0, 256, size=(300, 3))
    cols, head, delim, ext, want = {
        "pts": ([pts, rng.integers(-2048, 2048, size=(300, 1)), rgb], "300\n", " ", ".pts", None),
        "cloudcompare": ([pts, rgb, nrm], "//X Y Z R G B Nx Ny Nz\n", " ", ".txt", nrm),
        "colours": ([pts, rgb / 255.0], "", " ", ".xyz", None),
        "semicolons": ([pts, nrm], "", ";", ".txt", nrm),
        "normals": ([pts, nrm], "x,y,z,nx,ny,nz\n", ",", ".csv", nrm),
    }[layout]
    body = "".join(delim.join(f"{c:.6f}" for c in row) + "\n" for row in np.hstack(cols))
    s = load_scan(_write(tmp_path, f"scan{ext}", head + body))
    np.testing.assert_allclose(s.points, pts, atol=1e-6)
    if want is None:
        assert s.normals is None
    else:
        np.testing.assert_allclose(s.normals, want, atol=1e-6)


def test_point_cloud_normals_in_obj_and_pcl_names(tmp_path, rng):
    """An OBJ point cloud's ``vn`` lines, and PCL's ``normal_x normal_y normal_z`` in PLY (binary and ASCII), are its normals."""
    from meshreg.ply import read_ply

    pts = rng.normal(size=(200, 3))
    nrm = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    obj = _write(tmp_path, "cloud.obj", "".join(f"v {a:.6f} {b:.6f} {c:.6f}\n" for a, b, c in pts)
                 + "".join(f"vn {a:.6f} {b:.6f} {c:.6f}\n" for a, b, c in nrm))
    names = ("x", "y", "z", "normal_x", "normal_y", "normal_z", "curvature")
    header = "element vertex 200\n" + "".join(f"property float {c}\n" for c in names) + "end_header\n"
    data = np.hstack([pts, nrm, np.zeros((200, 1))])
    binary = _write(tmp_path, "pcl.ply", ("ply\nformat binary_little_endian 1.0\n" + header).encode() + data.astype("<f4").tobytes())
    text = _write(tmp_path, "pcl_ascii.ply", "ply\nformat ascii 1.0\n" + header + "".join(" ".join(f"{x:.6f}" for x in r) + "\n" for r in data))
    for p in (obj, binary, text):
        s = load_scan(p)
        np.testing.assert_allclose(s.points, pts, atol=1e-6)
        np.testing.assert_allclose(s.normals, nrm, atol=1e-6)
    assert read_ply(binary) is not None and read_ply(text) is not None


def _write(tmp_path, name, content):
    p = tmp_path / name
    p.write_bytes(content if isinstance(content, bytes) else content.encode())
    return p


BAD = {
    "missing": None,
    "empty.ply": b"",
    "unknown.abc": b"1 2 3\n",
    "random.ply": bytes(np.random.default_rng(1).integers(0, 256, 4096, dtype=np.uint8)),
    "random.obj": bytes(np.random.default_rng(2).integers(0, 256, 4096, dtype=np.uint8)),
    "truncated.ply": b"ply\nformat binary_little_endian 1.0\nelement vertex 1000\nproperty float x\nproperty float y\nproperty float z\nend_header\n" + b"\0" * 100,
    "nan.xyz": "\n".join(["1 2 3"] * 200 + ["nan 0 0"]),
    "inf.xyz": "\n".join([f"{i} {i%7} {i%5}" for i in range(200)] + ["inf 0 0"]),
    "one.xyz": "1 2 3\n",
    "collinear.xyz": "\n".join(f"{i} {2*i} {3*i}" for i in range(300)),
    "identical.xyz": "\n".join(["1 1 1"] * 300),
    "words.xyz": "a b c\nd e f\n",
    "nan_ascii.ply": "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\nnan 1 2\n1 1 1\n",
    "words_ascii.ply": "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\na b c\n",
    "truncated_ascii.ply": "ply\nformat ascii 1.0\nelement vertex 100\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n1 1 1\n",
    "short_row_ascii.ply": "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n1 1 1\n1 1\n",
    "badfaces.obj": "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n",
    "wrongshape.npy": None,
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_inputs_raise_one_line(tmp_path, name):
    if name == "missing":
        p = tmp_path / "nothing.ply"
    elif name == "wrongshape.npy":
        p = tmp_path / name
        np.save(p, np.zeros((10, 4, 2)))
    else:
        p = _write(tmp_path, name, BAD[name])
    before = p.read_bytes() if p.exists() else None
    with pytest.raises(MeshregError) as err:
        s = load_scan(p)
        # a file that loads must still be refused by registration's sanity checks
        from meshreg.prepare import make_frame

        make_frame(s)
    assert "\n" not in str(err.value)
    if name in ("short_row_ascii.ply", "truncated_ascii.ply"):  # says what is wrong, not numpy's words
        assert "header promises" in str(err.value), str(err.value)
    if before is not None:
        assert p.read_bytes() == before


def test_units_and_absurd_sizes(rng):
    from meshreg.prepare import detect_units, make_frame
    from meshreg.scan import Scan

    body = rng.normal(size=(500, 3)) * [0.2, 0.15, 0.5]
    body[:, 2] *= 1.7 / np.ptp(body[:, 2])
    assert detect_units(body) == "m"
    assert detect_units(body * 100) == "cm"
    assert detect_units(body * 1000) == "mm"
    with pytest.raises(MeshregError):
        make_frame(Scan(points=body * 1e6))  # km-sized in mm
    with pytest.raises(MeshregError):
        make_frame(Scan(points=body * 1e-5))  # micrometres


def test_up_axis_round_trip(rng):
    from meshreg.prepare import Frame, up_rotation

    p = rng.normal(size=(50, 3))
    for up in ("z", "y", "x", "-z", "-y", "-x"):
        r = up_rotation(up)
        assert np.allclose(r @ r.T, np.eye(3)) and np.isclose(np.linalg.det(r), 1)
        fr = Frame(0.001, r, "mm", up)
        np.testing.assert_allclose(fr.to_scan(fr.to_canonical(p)), p, atol=1e-12)
        axis = {"z": 2, "y": 1, "x": 0}[up.strip("-")]
        e = np.zeros(3)
        e[axis] = -1.0 if up.startswith("-") else 1.0
        np.testing.assert_allclose(r @ e, [0, 0, 1], atol=1e-12)


def test_landmark_file_errors(tmp_path):
    from meshreg.landmarks import load_landmarks

    cases = {
        "notjson.json": "{not json",
        "notlist.json": json.dumps({"vertex": 1}),
        "badindex.json": json.dumps([{"vertex": 99999, "point": [0, 0, 0]}]),
        "negindex.json": json.dumps([{"vertex": -1, "point": [0, 0, 0]}]),
        "badpoint.json": json.dumps([{"vertex": 1, "point": [0, 0]}]),
        "strpoint.json": json.dumps([{"vertex": 1, "point": ["a", 0, 0]}]),
        "dup.json": json.dumps([{"vertex": 1, "point": [0, 0, 0]}, {"vertex": 1, "point": [0, 0, 1]}]),
    }
    for name, text in cases.items():
        p = tmp_path / name
        p.write_text(text)
        with pytest.raises(MeshregError):
            load_landmarks(p, 100)
    ok = tmp_path / "ok.json"
    ok.write_text(json.dumps([{"vertex": 3, "point": [0.1, 0.2, 0.3]}]))
    idx, pts = load_landmarks(ok, 100)
    assert idx.tolist() == [3] and pts.shape == (1, 3)


def test_atomic_write_has_normal_permissions(tmp_path):
    from meshreg.io_utils import save_json

    old = os.umask(0o022)
    try:
        save_json(tmp_path / "r.json", {"a": 1})
    finally:
        os.umask(old)
    assert (tmp_path / "r.json").stat().st_mode & 0o777 == 0o644
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]  # no temporary file left


def test_outputs_appear_together_or_not_at_all(tmp_path, monkeypatch):
    """write_registration (register, demo, batch) stages its outputs: when drawing the picture fails after
    the mesh and report were written, none of them is left, nor any temporary file; on success all are."""
    from meshreg import cli, render
    from meshreg.io_utils import all_or_nothing, save_json
    from meshreg.registration import Registration

    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    f = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]])
    reg = Registration(vertices=v, faces=f, correspondences=np.full(4, -1), confidence=np.ones(4), method="nicp")
    outs = [tmp_path / "fit.ply", tmp_path / "fit.json", tmp_path / "fit.png"]

    def broken(*args, **kwargs):
        raise MeshregError("cannot draw")

    monkeypatch.setattr(render, "render_views", broken)
    with pytest.raises(MeshregError, match="cannot draw"):
        cli.write_registration(reg, *outs)
    assert list(tmp_path.iterdir()) == []
    monkeypatch.undo()
    cli.write_registration(reg, *outs)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in outs)
    assert len(load_scan(outs[0]).points) == 4
    with all_or_nothing():  # nested blocks join the outer one; nothing appears before its end
        with all_or_nothing():
            save_json(tmp_path / "a.json", {"a": 1})
        assert not (tmp_path / "a.json").exists()
    assert json.loads((tmp_path / "a.json").read_text()) == {"a": 1}
