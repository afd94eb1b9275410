"""Scan preparation: the side the normals point to (meshreg.geometry.normals_inward, prepare_target)."""
import numpy as np
import pytest

from meshreg import geometry, prepare
from meshreg.scan import Scan
from meshreg.synth import SynthOptions, body_case


def _ellipsoid(rng, n=3000, noise=0.002, upper_only=False):
    """Points (n, 3) on an ellipsoid of 0.3 x 0.2 x 0.8 m semi-axes with their outward normals."""
    d = rng.normal(size=(n, 3))
    if upper_only:
        d[:, 0] = np.abs(d[:, 0])  # the half a camera on +x sees
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    axes = np.array([0.3, 0.2, 0.8])
    p = d * axes
    normals = geometry._normalise(p / axes**2)
    return p + rng.normal(scale=noise, size=p.shape), normals


def test_convex_share_matches_a_slow_reference(rng):
    from scipy.spatial import cKDTree

    p, n = _ellipsoid(rng, 600, noise=0.01)
    n[::3] *= -1  # a third of them flipped
    _, nbr = cKDTree(p).query(p, k=12)
    slow = []
    for i in range(len(p)):
        d = p[nbr[i, 1:]] - p[i]
        along = d @ n[i]
        across = (d**2).sum(1) - along**2
        slow.append(np.polyfit(across, along, 1)[0] < 0)
    assert geometry.convex_share(p, n, k=12) == pytest.approx(np.mean(slow))


@pytest.mark.parametrize("upper_only", [False, True])
def test_inward_normals_are_told_from_outward_ones(rng, upper_only):
    p, n = _ellipsoid(rng, upper_only=upper_only)
    assert not geometry.normals_inward(p, n)
    assert geometry.normals_inward(p, -n)
    assert geometry.convex_share(p, n) > 0.9


def test_a_mesh_wound_the_other_way_gets_the_same_target(anny):
    """A body mesh with its faces' winding reversed (as an export to a mirrored frame leaves it): its
    normals come out inward and are turned: they agree with those of the mesh as it was (the surface is
    sampled elsewhere: a face's corners come in another order)."""
    from scipy.spatial import cKDTree

    scan = body_case(3, SynthOptions(kind="mesh", wideness=0.35)).scan
    frame = prepare.make_frame(scan)
    as_is = prepare.prepare_target(scan, frame, rng=np.random.default_rng(0))
    reversed_ = prepare.prepare_target(Scan(points=scan.points, faces=scan.faces[:, ::-1].copy()), frame, rng=np.random.default_rng(0))
    assert not as_is.normals_flipped and reversed_.normals_flipped
    _, near = cKDTree(as_is.points).query(reversed_.points)
    assert np.mean(np.einsum("nd,nd->n", reversed_.normals, as_is.normals[near]) > 0) > 0.98


def test_winding_disagreement_counts_edges_run_the_same_way(rng):
    import trimesh

    faces = trimesh.creation.icosphere(3).faces
    assert geometry.winding_disagreement(faces) == 0.0
    assert geometry.winding_disagreement(faces[:, ::-1]) == 0.0  # reversed, but consistently
    one = faces.copy()
    one[0] = one[0, ::-1]
    assert geometry.winding_disagreement(one) == pytest.approx(3 / len(geometry.unique_edges(faces)))
    mixed = faces.copy()
    turn = rng.random(len(faces)) < 0.5
    mixed[turn] = mixed[turn, ::-1]
    assert 0.4 < geometry.winding_disagreement(mixed) < 0.6


def test_a_mesh_with_random_winding_gets_outward_normals(rng):
    """Each face wound at random: its faces' sides say nothing, and the samples' normals are
    estimated as a point cloud's (outward on a closed surface)."""
    import trimesh

    m = trimesh.creation.icosphere(5)
    v = np.asarray(m.vertices) * [0.3, 0.2, 0.8]
    faces = m.faces.copy()
    turn = rng.random(len(faces)) < 0.5
    faces[turn] = faces[turn, ::-1]
    scan = Scan(points=v, faces=faces)
    t = prepare.prepare_target(scan, prepare.frame_for("m", "z"), max_points=8000, remove_floor=False, rng=np.random.default_rng(0))
    outward = geometry._normalise(t.points / np.array([0.3, 0.2, 0.8]) ** 2)
    assert np.mean(np.einsum("nd,nd->n", t.normals, outward) > 0.9) > 0.97


def test_a_single_view_with_inward_normals_is_turned(anny):
    """A single view whose outward normals mostly point toward the points' centroid (55% of them here):
    its curvature alone decides, as made and with its normals negated."""
    scan = body_case(6031, SynthOptions(kind="partial", wideness=0.35, yaw_deg=None, noise_mm=3.0, n_points=40_000)).scan
    frame = prepare.make_frame(scan)
    as_made = prepare.prepare_target(scan, frame, rng=np.random.default_rng(0))
    c = as_made.points.mean(axis=0)
    assert np.mean(np.einsum("nd,nd->n", as_made.normals, as_made.points - c) > 0) < 0.5  # the centroid test would mislead
    inward = prepare.prepare_target(Scan(points=scan.points, normals=-scan.normals), frame, rng=np.random.default_rng(0))
    assert not as_made.normals_flipped and inward.normals_flipped
    np.testing.assert_array_equal(inward.normals, as_made.normals)


def test_a_body_part_seen_apart_from_the_rest_is_not_stray(anny):
    """A single view shows this body's left hand apart from the rest (its wrist hidden): a cluster of
    ~500 points, 1.7% of the largest, which the stray filter once dropped (clusters under 2% of the
    largest were stray), while the fit needs it. Stray points scattered round a body still go."""
    from scipy.spatial import cKDTree

    from meshreg import body

    case = body_case(6034, SynthOptions(kind="partial", wideness=0.35, yaw_deg=None, noise_mm=3.0, n_points=40_000))
    target = prepare.prepare_target(case.scan, prepare.make_frame(case.scan), rng=np.random.default_rng(0))
    parts = body.vertex_sided_parts()
    _, nearest = cKDTree(case.gt).query(case.scan.points)
    hand = parts[nearest] == list(body.SIDED_PART_NAMES).index("left hand")
    assert hand.sum() > 300
    assert np.isin(np.flatnonzero(hand), target.kept_raw).mean() > 0.99
    assert target.removed["stray"] < 20
    # kept apart from the main surface: the fit sees the hand, LVD does not (were it an object, it would throw LVD off)
    on_hand = hand[target.kept_raw]
    assert target.apart[on_hand].mean() > 0.99 and target.apart[~on_hand].mean() < 0.001
    assert len(target.main_points) == (~target.apart).sum()
    strays = body_case(6034, SynthOptions(kind="partial", wideness=0.35, yaw_deg=None, noise_mm=3.0, n_points=40_000,
                                          stray=300)).scan
    cleaned = prepare.prepare_target(strays, prepare.make_frame(strays), rng=np.random.default_rng(0))
    assert cleaned.removed["stray"] >= 250
    assert np.isin(np.flatnonzero(hand), cleaned.kept_raw).mean() > 0.99


def test_a_small_object_beside_the_body_is_kept_apart_from_what_lvd_sees(anny):
    """A 6 cm ball of 400 points 60 cm beside a full scan: kept (a cluster of 1% of the body's points could be
    a body part), but apart: LVD centred on the scan with the ball in it was thrown off (442 mm V2V, against
    2.2 mm with the ball removed; 2.3 mm with LVD on the main surface, BENCHMARKS "Session 38")."""
    rng = np.random.default_rng(3)
    case = body_case(41100, SynthOptions(kind="points", wideness=0.35, yaw_deg=None, noise_mm=3.0, n_points=40_000))
    p, n = case.scan.points, case.scan.normals
    d = rng.normal(size=(400, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    centre = p.mean(0) + np.array([(p[:, 0] - p[:, 0].mean()).max() + 0.6, 0.0, 0.0])
    scan = Scan(points=np.vstack([p, centre + 0.06 * d]), normals=np.vstack([n, d]))
    target = prepare.prepare_target(scan, prepare.make_frame(scan), rng=np.random.default_rng(0))
    in_ball = np.linalg.norm(target.points - centre, axis=1) < 0.07
    assert in_ball.sum() > 300 and target.removed["stray"] < 20
    np.testing.assert_array_equal(target.apart, in_ball)
    plain = prepare.prepare_target(case.scan, prepare.make_frame(case.scan), rng=np.random.default_rng(0))
    assert plain.apart is None and plain.main_points is plain.points


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_a_given_camera_eye_orients_normals_and_is_the_views_camera(rng, dtype):
    """``camera_eye`` (the scan's units and frame): an ellipsoid's view from a pinhole camera 1.5 m away, in millimetres
    with its up axis along y, without normals, gets every estimated normal facing the eye (the truth's sign) and
    the eye, in canonical metres, as its camera; with its own normals the eye only checks them. An eye among the points,
    one the scan's normals face away from, one behind a view without normals, one that sees a whole scan's far side, or
    not three finite numbers is refused in one line."""
    from scipy.spatial import cKDTree

    from meshreg.errors import MeshregError
    from meshreg.synth import visible_from_point

    p, n = _ellipsoid(rng, 20000, noise=0.0)
    seen = visible_from_point(p, n, np.zeros(3), 30.0, 1.5, pixel=0.01)
    eye_m = 1.5 * np.array([np.cos(np.pi / 6), np.sin(np.pi / 6), 0.0])
    y_up = lambda a: a[:, [0, 2, 1]] * [1, 1, -1]  # z up -> y up (a right-handed turn)
    pts, eye = (1000 * y_up(p[seen])).astype(dtype), 1000 * y_up(eye_m[None])[0]
    frame = prepare.make_frame(Scan(points=pts), "mm", "y")
    target = prepare.prepare_target(Scan(points=pts), frame, remove_floor=False, camera_eye=eye)
    assert np.allclose(target.eye, frame.to_canonical(eye))
    assert np.isclose(np.linalg.norm(target.eye - frame.to_canonical(pts).mean(0)), np.linalg.norm(eye_m - p[seen].mean(0)), atol=1e-4)
    assert np.array_equal(target.camera.eye, target.eye) and np.allclose(target.camera.view, geometry._normalise(target.eye - target.points.mean(0)))
    truth = geometry._normalise(frame.vectors_to_canonical(y_up(n[seen])))
    _, near = cKDTree(frame.to_canonical(pts)).query(target.points)
    assert np.mean(np.einsum("nd,nd->n", target.normals, truth[near]) > 0) > 0.999
    with_normals = Scan(points=pts, normals=y_up(n[seen]).astype(dtype))
    kept = prepare.prepare_target(with_normals, frame, remove_floor=False, camera_eye=eye)
    assert np.array_equal(kept.eye, target.eye) and not kept.normals_flipped
    inward = prepare.prepare_target(Scan(points=pts, normals=-with_normals.normals), frame, remove_floor=False, camera_eye=eye)
    assert inward.normals_flipped and np.mean(np.einsum("nd,nd->n", inward.normals, inward.eye - inward.points) > 0) > 0.95
    for bad, why in ((eye * [-1, 1, -1], "face the camera eye"), (pts[0], "from the scan's points"), ([1.0, 2.0], "three finite"),
                     ([np.nan, 0, 0], "three finite"), ("x", "three finite")):
        with pytest.raises(MeshregError, match=why):
            prepare.prepare_target(with_normals, frame, remove_floor=False, camera_eye=bad)
    mirrored = 2 * pts.astype(np.float64).mean(0) - eye  # behind the view: its surface curves toward that eye
    with pytest.raises(MeshregError, match="curves toward it"):
        prepare.prepare_target(Scan(points=pts), frame, remove_floor=False, camera_eye=mirrored)
    whole = Scan(points=(1000 * y_up(p)).astype(dtype))  # all round: half of it hidden from the eye
    with pytest.raises(MeshregError, match="behind others"):
        prepare.prepare_target(whole, frame, remove_floor=False, camera_eye=eye)
    assert prepare.seen_from_eye(frame.to_canonical(pts), target.eye) > 0.8 > 0.5 > prepare.seen_from_eye(frame.to_canonical(whole.points), target.eye)
