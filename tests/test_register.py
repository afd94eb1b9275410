"""Registration end to end: generic templates, agreement with trimesh, Anny via the CLI."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from meshreg import Template, register
from meshreg.scan import Scan


def _pair(seed=0):
    rng = np.random.default_rng(seed)
    s = trimesh.creation.icosphere(subdivisions=3)
    v, f = np.asarray(s.vertices) * [0.29, 0.12, 0.12], np.asarray(s.faces, np.int64)
    a = np.diag([1.1, 0.9, 1.05])
    gt = v @ a.T + [0.01, 0.0, 0.02]
    dense = trimesh.Trimesh(gt, f).subdivide().subdivide()
    return v, f, gt, dense


def test_generic_template_on_ellipsoid():
    v, f, gt, dense = _pair()
    reg = register(Scan(points=np.asarray(dense.vertices), faces=np.asarray(dense.faces)), template=Template(v, f, "ellipsoid"), units="m")
    assert reg.vertices.shape == v.shape
    err = np.linalg.norm(reg.vertices - gt, axis=1)
    assert err.mean() < 0.005  # 5 mm on a 0.6 m ellipsoid (measured 4.4 mm; trimesh nricp_amberg 8.3 mm)
    assert reg.report()["method"] == "nicp"


def test_agrees_with_trimesh_on_easy_pair():
    from trimesh.registration import nricp_amberg

    v, f, gt, dense = _pair(1)
    ours = register(Scan(points=np.asarray(dense.vertices), faces=np.asarray(dense.faces)), template=Template(v, f, "ellipsoid"), units="m")
    peer = nricp_amberg(trimesh.Trimesh(v, f, process=False), dense)
    gap = np.linalg.norm(ours.vertices - peer, axis=1).mean()
    assert gap < 0.01, gap  # within 1 cm of each other on a 58 cm shape
    assert np.linalg.norm(ours.vertices - gt, axis=1).mean() <= np.linalg.norm(peer - gt, axis=1).mean() + 1e-3


@pytest.mark.parametrize("units", ["mm", "in"])
def test_output_in_scan_units_and_frame(units):
    """The same scan in mm (or inches) and y-up gives the same fit, in those units and y-up (a Template
    object is canonical)."""
    from meshreg.prepare import UNIT_SCALE, up_rotation

    v, f, gt, dense = _pair(2)
    base = register(Scan(points=np.asarray(dense.vertices), faces=np.asarray(dense.faces)), template=Template(v, f, "e"), units="m")
    r = up_rotation("y").T  # canonical z-up -> a y-up file
    per_m = 1.0 / UNIT_SCALE[units]
    scan = np.asarray(dense.vertices) @ r.T * per_m
    other = register(Scan(points=scan, faces=np.asarray(dense.faces)), template=Template(v, f, "e"), units=units, up="y")
    assert other.units == units
    np.testing.assert_allclose(other.vertices / per_m @ r, base.vertices, atol=2e-3)


def test_up_candidates_doubt_only_a_body_lying_along_x_or_y():
    """A standing body read z-up raises no doubt (any pose, facing or view); the same body in a
    y-up file read z-up makes y (both signs) a candidate; a floor names the signed axis it lies under."""
    from meshreg import cli, prepare
    from meshreg.prepare import up_candidates, up_rotation
    from meshreg.synth import SynthOptions, body_case

    assert cli.UP_CHOICES == prepare.UP_CHOICES

    for seed, (w, kind) in enumerate([(0.0, "points"), (1.0, "points"), (0.35, "partial")]):
        pts = body_case(40 + seed, SynthOptions(kind=kind, wideness=w, yaw_deg=None, n_points=5000)).scan.points
        assert up_candidates(pts) == [], seed
        assert {"y", "-y"} <= set(up_candidates(pts @ up_rotation("y"))), seed  # the same body, y up
        assert {"x", "-x"} <= set(up_candidates(pts @ up_rotation("x"))), seed  # and x up
    floored = body_case(43, SynthOptions(kind="points", floor=True, yaw_deg=None, n_points=5000)).scan.points
    assert prepare.floor_under(floored, "z").mean() > 0.3
    assert not any(prepare.floor_under(floored, a).any() for a in ("x", "-x", "y", "-y"))  # it lies under z alone
    camera = floored @ up_rotation("-y")  # a depth camera's own frame (y down) with the floor it sees: as long along x and z
    assert "-y" in up_candidates(camera) and "y" not in up_candidates(camera)


def test_up_auto_registers_a_y_up_body(anny):
    """With the default up="auto", a body scan in a y-up millimetre file is registered as if --up y
    had been given: the report says which axes were tried, and the fit is in the file's frame."""
    from meshreg import metrics
    from meshreg.prepare import up_rotation
    from meshreg.synth import SynthOptions, body_case

    case = body_case(71, SynthOptions(kind="points", wideness=0.35, yaw_deg=None, noise_mm=3.0, n_points=8000))
    to_file = up_rotation("y").T * 1000.0  # canonical z-up metres -> a y-up mm file
    reg = register(Scan(points=case.scan.points @ to_file.T))
    check = reg.info["up_check"]
    assert reg.info["up"] == "y" and check["chosen"] == "y", check
    assert check["start_scores_mm"]["y"] < 0.7 * min(v for k, v in check["start_scores_mm"].items() if k != "y"), check
    v2v = metrics.v2v(reg.vertices, case.gt @ to_file.T, 0.001)["v2v_mean_mm"]  # mm -> m
    assert v2v < 30.0, v2v  # measured 9 mm on such a scan with --up y


def _run(*args, **kw):
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    return subprocess.run([sys.executable, "-m", "meshreg.cli", *args], capture_output=True, text=True, env=env, **kw)


@pytest.fixture(scope="module")
def synth_case(tmp_path_factory, anny):
    out = tmp_path_factory.mktemp("case")
    r = _run("synth", str(out), "--seed", "3", "--points", "30000", "--landmarks", "24")
    assert r.returncode == 0, r.stderr
    return out


# the CLI as `python -m meshreg.cli`, then which of the modules a registration should not need it imported
# (cli.main, not cli.entry: entry leaves the process at once, before the check could run)
_WATCHED = ("import sys\nfrom meshreg.cli import main\ncode = main(sys.argv[1:])\n"
            "print('imported:', [m for m in ('anny', 'roma', 'torch._dynamo') if m in sys.modules], file=sys.stderr)\nsys.exit(code)")


def test_cli_register_end_to_end(synth_case, tmp_path):
    """... without importing anny, roma or torch's compiler stack (~1.3 s of start-up: Anny's constants
    come from meshreg.anny_data's cache, the rotations and L-BFGS are our own)."""
    scan = synth_case / "scan.ply"
    before = scan.read_bytes()
    out = tmp_path / "fit.ply"
    args = ["register", str(scan), "-o", str(out), "--report", str(tmp_path / "r.json"), "--png", str(tmp_path / "r.png"), "-q"]
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    r = subprocess.run([sys.executable, "-c", _WATCHED, *args], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    assert "imported: []" in r.stderr, r.stderr
    r = subprocess.run([sys.executable, "-c", _WATCHED, "register", str(scan), "-o", str(tmp_path / "nicp.ply"), "--method", "nicp", "-q"],
                       capture_output=True, text=True, env=env)  # NICP alone and its shape prior too
    assert r.returncode == 0 and "imported: []" in r.stderr, r.stderr
    assert scan.read_bytes() == before
    # a fresh process reads and prepares the scan in a fork while torch loads; here torch is loaded: the same fit
    here = register(str(scan), method="nicp").vertices.astype(np.float32)
    assert np.array_equal(np.asarray(trimesh.load(tmp_path / "nicp.ply", process=False).vertices, np.float32), here)
    fit = trimesh.load(out, process=False)
    assert len(fit.vertices) == 13718
    gt = np.load(synth_case / "gt.npy")
    v2v = np.linalg.norm(np.asarray(fit.vertices) - gt, axis=1).mean() * 1000
    assert v2v < 25.0, v2v
    rep = json.loads((tmp_path / "r.json").read_text())
    assert {"prepare", "lvd", "anny_fit", "nicp", "total"} <= set(rep["timings_s"])
    assert rep["settings"]["cpu"]["omp_wait_policy"] in ("active", "passive") and rep["settings"]["cpu"]["torch_threads"] >= 1
    assert (tmp_path / "r.png").stat().st_size > 10_000
    cov = rep["coverage"]  # a full synthetic scan: the scan covers the whole fit, each side's limbs named apart
    assert cov["covered_share"] > 0.98 and min(cov["parts"].values()) > 0.9 and {"left hand", "right foot"} <= set(cov["parts"]), cov


def test_cli_landmarks(synth_case, tmp_path):
    out = tmp_path / "fit.npy"
    r = _run("register", str(synth_case / "scan.ply"), "-o", str(out), "--landmarks", str(synth_case / "landmarks.json"), "-q")
    assert r.returncode == 0, r.stderr
    assert np.load(out).shape == (13718, 3)


@pytest.mark.parametrize(
    "args",
    [
        ["register", "NOPE.ply", "-o", "{tmp}/o.ply"],
        ["register", "{scan}", "-o", "{tmp}/o.xyz"],
        ["register", "{scan}", "-o", "{scan}"],
        ["register", "{scan}", "-o", "{tmp}/o.ply", "--landmarks", "{tmp}/missing.json"],
        ["register", "{scan}", "-o", "{tmp}/o.ply", "--units", "furlong"],
        ["register", "{scan}", "-o", "{tmp}/o.ply", "--template", "{tmp}/none.obj"],
        ["synth", "{tmp}/s", "--pose", "sideways"],
    ],
)
def test_cli_bad_input(synth_case, tmp_path, args):
    scan = synth_case / "scan.ply"
    before = scan.read_bytes()
    argv = [a.format(tmp=tmp_path, scan=scan) for a in args]
    r = _run(*argv)
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "o.ply").exists()
    assert scan.read_bytes() == before


def test_cli_register_a_depth_view_through_its_given_camera_eye(anny, tmp_path):
    """A depth sensor's view without normals, in millimetres (``meshreg synth --kind partial --camera-m 2``, whose
    meta.json names the camera's eye): ``register --camera-eye`` turns its normals toward the eye and judges the view
    through it, as the report says; the eye given among the points is refused in one line, nothing written."""
    r = _run("synth", str(tmp_path / "dv"), "--kind", "partial", "--camera-m", "2", "--no-normals", "--units", "mm", "--seed", "12003")
    assert r.returncode == 0, r.stderr
    meta = json.loads((tmp_path / "dv" / "meta.json").read_text())
    eye = ",".join(f"{v:.1f}" for v in meta["camera_eye"])
    out, rep = tmp_path / "fit.ply", tmp_path / "r.json"
    r = _run("register", str(tmp_path / "dv" / "scan.ply"), "-o", str(out), "--report", str(rep), "--camera-eye=" + eye, "-q")
    assert r.returncode == 0, r.stderr
    camera = json.loads(rep.read_text())["prealign"]["camera"]
    assert camera["kind"] == "pinhole" and camera["given"] and 1.5 < camera["eye_distance_m"] < 2.0, camera
    v2v = np.linalg.norm(np.asarray(trimesh.load(out, process=False).vertices) - np.load(tmp_path / "dv" / "gt.npy"), axis=1).mean()
    assert v2v < 30.0, v2v  # millimetres
    point = ",".join(f"{v:.1f}" for v in trimesh.load(tmp_path / "dv" / "scan.ply", process=False).vertices[0])
    r = _run("register", str(tmp_path / "dv" / "scan.ply"), "-o", str(tmp_path / "o.ply"), "--camera-eye=" + point, "-q")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "camera eye" in r.stderr, r.stderr
    assert not (tmp_path / "o.ply").exists()


def test_hand_template_registers_an_open_hand(anny):
    """The anny-hand template: one connected piece of Anny's mesh; NICP fits an open hand in any facing."""
    import importlib.util

    import trimesh

    from meshreg.api import register
    from meshreg.template import load_template

    tm = load_template("anny-hand")
    assert len(tm.vertices) == 1602 and len(trimesh.Trimesh(tm.vertices, tm.faces, process=False).split(only_watertight=False)) == 1
    spec = importlib.util.spec_from_file_location("hand_eval", Path(__file__).resolve().parents[1] / "benchmarks" / "hand_eval.py")
    hand_eval = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(hand_eval)
    scan, gt = hand_eval.hand_case(7000, 0.0, "full")
    reg = register(scan, template=tm, method="nicp")
    assert reg.vertices.shape == gt.shape
    assert np.linalg.norm(reg.vertices - gt, axis=1).mean() * 1000 < 6.0  # measured 1.8 mm


def test_coarse_template_does_not_depend_on_which_copy_asks_first():
    """A registration in the same process must not change the next one: the working mesh (and
    its embedding) is decimated from the original template, even when a shaped copy (the
    shape prior's) asks for it first."""
    import trimesh

    from meshreg.template import Template

    s = trimesh.creation.icosphere(subdivisions=3)
    v, f = np.asarray(s.vertices, float), np.asarray(s.faces, np.int64)
    fresh = Template(v, f).coarse(200)
    base = Template(v, f)
    shaped = base.with_vertices(v * [1.0, 1.6, 0.7] + np.random.default_rng(0).normal(0, 0.02, v.shape))
    c = shaped.coarse(200)  # the copy asks first
    assert base.coarse(200) is c
    np.testing.assert_array_equal(c.vertices, fresh.vertices)
    np.testing.assert_array_equal(c.faces, fresh.faces)
    np.testing.assert_allclose(c.embed_bary, fresh.embed_bary)
    np.testing.assert_allclose(c.vertices_for(shaped.vertices), fresh.vertices_for(shaped.vertices))


def test_fit_quality_flags_a_body_that_misses_the_scan(anny):
    """fit_quality on the Anny body: the scan's own body is not suspect; the same body turned
    90 degrees about the vertical (a wrong pose) is; other templates get the score only."""
    from meshreg.api import fit_quality
    from meshreg.synth import SynthOptions, body_case

    case = body_case(3, SynthOptions(kind="points", wideness=0.3, yaw_deg=0.0, noise_mm=3.0, n_points=20_000))
    good = fit_quality(case.gt, case.scan.points, "anny")
    assert not good["suspect"] and good["fit_score_mm"] < 12, good
    c = case.gt.mean(0)
    turned = (case.gt - c) @ np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]).T + c
    bad = fit_quality(turned, case.scan.points, "anny")
    assert bad["suspect"] and bad["fit_score_mm"] > 15, bad
    assert "suspect" not in fit_quality(turned, case.scan.points, "mesh")


def test_fit_quality_flags_a_body_nicp_laid_onto_the_scan(anny):
    """A result on the scan's surface is still suspect when the hybrid's Anny body before NICP explained
    a full scan poorly (``SUSPECT_BODY_RELATIVE`` times a perfect fit's score); the body's score counts only
    where the result is that body on a full scan (not a single view's view_score, not NICP alone's win)."""
    from meshreg.api import SUSPECT_BODY_RELATIVE, _body_score, fit_quality
    from meshreg.synth import SynthOptions, body_case

    case = body_case(3, SynthOptions(kind="points", wideness=0.3, yaw_deg=0.0, noise_mm=3.0, n_points=40_000))
    on_surface = fit_quality(case.gt, case.scan.points, "anny")
    perfect = on_surface["perfect_fit_mm"]
    good_body = fit_quality(case.gt, case.scan.points, "anny", 1.2 * perfect / 1000)
    bad_body = fit_quality(case.gt, case.scan.points, "anny", (SUSPECT_BODY_RELATIVE * perfect + 1.0) / 1000)
    assert not on_surface["suspect"] and "body_score_mm" not in on_surface
    assert not good_body["suspect"] and good_body["body_score_mm"] == round(1.2 * perfect, 2), good_body
    assert bad_body["suspect"] and bad_body["fit_score_mm"] == on_surface["fit_score_mm"], bad_body
    full = {"scores_are": "fit_score", "hybrid_choice": "anny", "anny_body_score": 0.03}
    assert _body_score(full) == 0.03
    assert _body_score({**full, "scores_are": "view_score"}) is None and _body_score({**full, "hybrid_choice": "nicp"}) is None


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_fit_quality_flags_the_points_a_fit_leaves_unexplained(anny, dtype):
    """A fit whose hand lies 5 cm from the scan's hand leaves that hand's points unexplained: the report's
    ``fit_quality`` (``unexplained``) flags it by ``unexplained_share`` while its relative score stays under
    ``SUSPECT_RELATIVE`` (the hybrid's second-opinion trigger, without it, does not); the scan's own body is not
    flagged. The share, measured to the fit's vertices, face centres and edge midpoints, is bracketed by trimesh's exact
    point-to-surface distances (never below the share beyond ``far``, never above the share beyond ``far`` less 5 mm)."""
    import trimesh

    from meshreg import body
    from meshreg.api import SUSPECT_RELATIVE, SUSPECT_UNEXPLAINED, UNEXPLAINED_M, fit_quality, unexplained_share
    from meshreg.synth import SynthOptions, body_case

    case = body_case(3, SynthOptions(kind="points", wideness=0.3, yaw_deg=0.0, noise_mm=3.0, n_points=40_000))
    gt, pts = case.gt.astype(dtype), case.scan.points.astype(dtype)
    hand = body.vertex_sided_parts() == body.SIDED_PART_NAMES.index("right hand")
    off = gt.copy()
    off[hand] += np.array([0.0, 0.0, 0.05], dtype)
    good, bad = fit_quality(gt, pts, "anny", unexplained=pts), fit_quality(off, pts, "anny", unexplained=pts)
    assert not good["suspect"] and good["unexplained_share"] < 0.1 * SUSPECT_UNEXPLAINED, good
    assert good["unexplained_beyond_mm"] == pytest.approx(1000.0 * UNEXPLAINED_M)  # 3 mm of noise: 5x is nearer than 2 cm
    assert bad["suspect"] and bad["unexplained_share"] > SUSPECT_UNEXPLAINED and bad["relative_score"] < SUSPECT_RELATIVE, bad
    assert not fit_quality(off, pts, "anny")["suspect"] and "unexplained_share" not in fit_quality(off, pts, "anny")
    near = pts[np.linalg.norm(pts - gt[hand].mean(0), axis=1) < 0.25]
    exact = trimesh.Trimesh(off, body.faces(), process=False).nearest.on_surface(near)[1]
    share = unexplained_share(off.astype(np.float64), body.faces(), near)
    assert np.mean(exact > UNEXPLAINED_M) <= share <= np.mean(exact > UNEXPLAINED_M - 0.005), (share, np.mean(exact > UNEXPLAINED_M))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_fit_quality_is_relative_to_body_size_and_scan_noise(anny, dtype):
    """A perfect fit's score grows with the body's size (its vertex spacing) and the scan's noise, so
    ``suspect`` compares ``fit_score_mm`` with ``perfect_fit_mm``: the same scan and fit at 0.4 times the size
    (a small child) keep their ``relative_score``; a large adult's true body under 10 mm of noise (scoring
    over the old absolute 15 mm) is not suspect, and ``scan_noise_mm`` finds the noise across the surface
    (10 mm isotropic: 5.8 mm along the normal), its unexplained points counted beyond 5x that; the turned body is
    suspect at both sizes."""
    from meshreg.api import fit_quality
    from meshreg.synth import SynthOptions, body_case

    case = body_case(3, SynthOptions(kind="points", wideness=0.3, yaw_deg=0.0, noise_mm=3.0, n_points=40_000))
    gt, pts = case.gt.astype(dtype), case.scan.points.astype(dtype)
    c = gt.mean(0)
    turned = (gt - c) @ np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype).T + c
    small = lambda x: (x - c) * 0.4 + c
    full, child = fit_quality(gt, pts, "anny"), fit_quality(small(gt), small(pts), "anny")
    assert not full["suspect"] and not child["suspect"], (full, child)
    assert abs(child["relative_score"] - full["relative_score"]) < 0.02 and child["fit_score_mm"] < 0.45 * full["fit_score_mm"]
    assert fit_quality(turned, pts, "anny")["suspect"] and fit_quality(small(turned), small(pts), "anny")["suspect"]
    assert fit_quality(gt, pts, "anny", partial=True)["suspect"] is False
    noisy = body_case(5001, SynthOptions(kind="points", wideness=0.35, noise_mm=10.0, n_points=40_000))
    q = fit_quality(noisy.gt, noisy.scan.points, "anny", unexplained=noisy.scan.points)
    assert q["fit_score_mm"] > 15 and not q["suspect"] and 0.9 < q["relative_score"] < 1.1, q
    assert 5.0 < q["scan_noise_mm"] < 6.5, q
    assert q["unexplained_beyond_mm"] == pytest.approx(5.0 * q["scan_noise_mm"], abs=0.05), q  # 5x the noise, past 2 cm


def test_fit_quality_means_the_same_on_a_sparse_scan(anny):
    """The report's fit_score less what sparse sampling adds (``sampling_excess``): the scan's own body
    scores within 1.5 mm at 2,000 points (random, or on a voxel grid) and at 40,000, where the raw
    fit_score differs by 6-9 mm and flags a perfect fit as suspect; a wrong body stays suspect."""
    from meshreg import geometry
    from meshreg.api import fit_quality, fit_score, sampling_excess
    from meshreg.synth import SynthOptions, body_case

    dense = body_case(4, SynthOptions(kind="points", wideness=0.35, noise_mm=3.0, n_points=200_000))
    ref = fit_quality(dense.gt, dense.scan.points[:40_000], "anny")["fit_score_mm"]
    assert sampling_excess(dense.scan.points[:40_000]) == 0.0
    rng = np.random.default_rng(0)
    grid = geometry.voxel_downsample(dense.scan.points, 0.03)
    for pts in (dense.scan.points[rng.choice(200_000, 2000, replace=False)], dense.scan.points[grid]):
        assert 1000 < len(pts) < 4000
        raw = 1000.0 * fit_score(dense.gt, pts)
        q = fit_quality(dense.gt, pts, "anny")
        assert raw > ref + 5.0 and raw > 15.0  # uncorrected: a perfect fit would be suspect
        assert abs(q["fit_score_mm"] - ref) < 1.5 and not q["suspect"], (q, ref, raw)
        c = dense.gt.mean(0)
        turned = (dense.gt - c) @ np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]).T + c
        assert fit_quality(turned, pts, "anny")["suspect"]


def test_fit_score_sees_points_changed_in_place():
    """fit_score keeps the KD-trees of the last scans it scored; an array changed in place is re-indexed."""
    from scipy.spatial import cKDTree

    from meshreg.api import fit_score

    rng = np.random.default_rng(0)
    v, p = rng.normal(size=(100, 3)), rng.normal(size=(50_000, 3))
    before = fit_score(v, p)
    p += 1.0
    d_sf, _ = cKDTree(v).query(p)
    d_fs = np.sort(cKDTree(p).query(v)[0])[:80]
    assert fit_score(v, p) == pytest.approx(d_sf.mean() + d_fs.mean(), rel=1e-12) != before


def test_suspect_warning_is_one_line_with_the_relative_score(capsys):
    """``meshreg register``'s warning on a suspect fit: one stderr line naming the score, its multiple of a
    perfect fit's and the threshold of the scan's kind, and the share of points the fit leaves unexplained where
    that flagged it; nothing for a fit that is not suspect. The HTML report's title says the same."""
    from meshreg.cli import _html_title, warn_if_suspect

    class Reg:
        method = "hybrid"
        info = {"fit_quality": {"fit_score_mm": 13.6, "perfect_fit_mm": 8.4, "relative_score": 1.62, "single_view": True, "suspect": True}}

    warn_if_suspect(Reg)
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "1.62x" in err and "single view" in err, err
    assert "SUSPECT" in _html_title(Reg) and "1.62x a perfect fit" in _html_title(Reg)
    Reg.info["fit_quality"].update(single_view=False, suspect=False)
    warn_if_suspect(Reg)
    assert capsys.readouterr().err == "" and _html_title(Reg) == "meshreg hybrid - fit score 13.6 mm, 1.62x a perfect fit's"
    Reg.info["fit_quality"].update(relative_score=1.04, suspect=True, unexplained_share=0.0389)  # flagged by its unexplained points
    warn_if_suspect(Reg)
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "3.9% of its points lie over 2 cm from the fit, flagged above 1%" in err, err
    Reg.info["fit_quality"].update(unexplained_beyond_mm=31.0)  # a scan noisy enough that 5x its noise is farther
    warn_if_suspect(Reg)
    assert "3.9% of its points lie over 3.1 cm from the fit" in capsys.readouterr().err


def test_coarse_template_is_read_back_from_the_cache_as_built(tmp_path, monkeypatch):
    """The working mesh a process decimated is written to meshreg's cache folder and read back by the next
    (another Template of the same vertices and faces) exactly as built; a truncated file is built again."""
    import dataclasses

    import trimesh

    from meshreg.template import CoarseTemplate, Template

    monkeypatch.setenv("MESHREG_CACHE_DIR", str(tmp_path))
    s = trimesh.creation.icosphere(subdivisions=3)
    v, f = np.asarray(s.vertices, float), np.asarray(s.faces, np.int64)
    built = CoarseTemplate.build(Template(v, f), 200)
    first = Template(v, f).coarse(200)
    files = list(tmp_path.glob("coarse-*.npz"))
    assert len(files) == 1
    again = Template(v.copy(), f.copy()).coarse(200)
    for field in dataclasses.fields(CoarseTemplate):
        for c in (first, again):
            x, y = getattr(built, field.name), getattr(c, field.name)
            assert x.dtype == y.dtype and np.array_equal(x, y), field.name
    assert len(list(tmp_path.glob("coarse-*.npz"))) == 1 and Template(v, f).coarse(150) is not None
    assert len(list(tmp_path.glob("coarse-*.npz"))) == 2  # another size, another file
    files[0].write_bytes(files[0].read_bytes()[:100])
    np.testing.assert_array_equal(Template(v, f).coarse(200).embed_bary, built.embed_bary)


def test_anny_size_is_the_templates():
    """``ANNY_SIZE`` judges a scan's units before torch is imported (:func:`meshreg.api._scan_and_target`). Equal to
    1e-12, not to the bit: Anny's model, built from its assets on each machine, came out 2.7e-15 m taller on one host
    (session 48)."""
    from meshreg.template import ANNY_SIZE, load_template

    assert load_template("anny").size == pytest.approx(ANNY_SIZE, rel=1e-12)


def test_the_command_exits_with_its_code_and_all_it_printed(tmp_path):
    """``meshreg`` (``cli.entry``) leaves without the interpreter's teardown: its output is flushed
    first, into a pipe as into a file, and its exit code is main's."""
    r = subprocess.run([sys.executable, "-m", "meshreg.cli", "synth", str(tmp_path / "s"), "--seed", "2", "--points", "2000"],
                       capture_output=True, text=True)
    assert r.returncode == 0 and json.loads(r.stdout.strip().splitlines()[-1])["scan"].endswith("scan.ply"), r.stdout
    r = _run("register", str(tmp_path / "nope.ply"), "-o", str(tmp_path / "o.ply"))
    assert r.returncode == 2 and r.stderr.strip() == f"meshreg: error: {tmp_path / 'nope.ply'}: no such file"
