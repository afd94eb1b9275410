"""Synthetic ground truth: poses within limits, scans consistent with gt, families."""
import numpy as np
import pytest

from meshreg import poses, synth


def test_pose_sampler_within_limits(rng):
    for w in (0.0, 0.35, 1.0):
        for _ in range(20):
            a = poses.sample_pose_angles(rng, w)
            assert poses.within_limits(a)
    assert all(np.allclose(v, 0) for v in poses.sample_pose_angles(rng, 0.0).values())


def test_stances_are_within_limits_and_what_they_say(anny):
    """The structured poses keep the joint limits; the T-pose's upper arms are horizontal (elbow at the
    shoulder's height), sitting puts the knees at the hips' height, arms up lifts the hands above the head."""
    from meshreg import body

    ph = np.full(6, 0.5)
    for name in poses.FIRST_STANCES:  # the aimed stances go past the sampler's limits on purpose
        assert poses.within_limits(poses.stance_angles(name, ph)), name
    labels = body.bone_labels()
    with pytest.raises(ValueError):
        poses.stance_angles("dancing")

    def heads(name):
        from meshreg.anny_params import AnnyParams

        case = synth.body_case(3, synth.SynthOptions(kind="points", n_points=2000, stance=name, random_phenotype=False))

        pose = np.zeros((len(labels), 3))
        for bone, rv in poses.stance_angles(name, ph).items():
            pose[labels.index(bone)] = rv
        params = AnnyParams(ph, pose, np.zeros(3), np.zeros(3))
        np.testing.assert_allclose(params.vertices(canonical=True), case.gt, atol=1e-6)  # the scan's truth is that body
        return params.joints(canonical=True)

    j = heads("tpose")
    for side in "LR":
        up, low = j[labels.index("upperarm01." + side)], j[labels.index("lowerarm01." + side)]
        assert abs(low[2] - up[2]) < 0.01, (side, up, low)
    j = heads("sitting")
    assert abs(j[labels.index("lowerleg01.L")][2] - j[labels.index("upperleg01.L")][2]) < 0.05
    j = heads("arms_up")
    assert j[labels.index("wrist.L")][2] > j[labels.index("head")][2]


def test_aimed_stances_point_their_bones_where_they_say(anny):
    """Each bone of an aimed stance points along its direction (the right side mirrored) on any phenotype, a bent elbow
    or knee bends in its own plane (turned about its hinge's axis, ``poses.hinge_axis``), and the poses are what they
    say: arms crossed brings each wrist across to the body's middle, kneeling puts the knees near the feet's height."""
    import torch

    from meshreg import body

    m, labels = body.anny_model(), body.bone_labels()
    ph = np.array([0.2, 0.9, 0.4, 0.7, 0.1, 0.6])

    def heads(name):
        pose = poses.angles_to_pose(poses.stance_angles(name, ph), labels)
        with torch.no_grad(), body._quiet():
            out = m(pose_parameters=pose.to(m.dtype), phenotype_kwargs=torch.as_tensor(ph)[None])
        return out["bone_poses"][0, :, :3, 3].numpy()

    for name, aims in poses.AIMED_STANCES.items():
        h = heads(name)
        for side, sign in (("L", 1.0), ("R", -1.0)):
            for bone, direction in (poses.ONE_SIDED[name] if side == "R" and name in poses.ONE_SIDED else aims).items():
                full, end = (bone, poses.AIM_END[bone]) if bone.startswith("spine") else (f"{bone}.{side}", f"{poses.AIM_END[bone]}.{side}")
                got = h[labels.index(end)] - h[labels.index(full)]
                want = np.asarray(direction) * [sign, 1, 1]
                cos = got @ want / np.linalg.norm(got) / np.linalg.norm(want)
                assert cos > np.cos(np.deg2rad(1.0)), (name, full, np.degrees(np.arccos(min(cos, 1.0))))
        rest = body.rest_bone_heads(ph)  # a bent elbow or knee turns about its hinge's axis (not sideways)
        for side, sign in (("L", 1.0), ("R", -1.0)):
            side_aims = poses.ONE_SIDED[name] if side == "R" and name in poses.ONE_SIDED else aims
            for limb, child in poses.HINGED.items():
                if limb not in side_aims or child not in side_aims:
                    continue
                a, b = (np.asarray(side_aims[k]) * [sign, 1, 1] for k in (limb, child))
                if np.degrees(np.arccos(a @ b / np.linalg.norm(a) / np.linalg.norm(b))) < poses.HINGE_STRAIGHT_DEG:
                    continue
                at = lambda bone: rest[labels.index(f"{bone}.{side}")]
                axis = poses.hinge_axis(f"{child}.{side}", at(child) - at(limb))
                bend = np.cross(at(child) - at(limb), at(poses.AIM_END[child]) - at(child))  # the arm's rest bend
                assert child != "lowerarm01" or axis @ bend / np.linalg.norm(bend) > np.cos(np.deg2rad(5.0))
                rv = poses.stance_angles(name, ph)[f"{child}.{side}"]
                cos = abs(rv @ axis) / np.linalg.norm(rv)
                assert cos > np.cos(np.deg2rad(3.0)), (name, side, child, np.degrees(rv))
    h = heads("arms_crossed")  # +x is the body's left
    x = lambda b: h[labels.index(b)][0]
    assert x("wrist.L") < min(x("lowerarm01.L") - 0.1, 0.05) and x("wrist.R") > max(x("lowerarm01.R") + 0.1, -0.05)
    h = heads("kneeling")
    assert abs(h[labels.index("lowerleg01.L")][2] - h[labels.index("foot.L")][2]) < 0.1


def test_body_case_gt_lies_on_scan(anny):
    from scipy.spatial import cKDTree

    case = synth.body_case(5, synth.SynthOptions(kind="points", n_points=20000, noise_mm=0.0, wideness=0.35, units="mm", yaw_deg=None, offset_m=0.3))
    assert case.gt.shape == (13718, 3)
    d, _ = cKDTree(case.scan.points).query(case.gt)
    assert np.median(d) < 10.0  # mm: gt vertices sit on the sampled surface
    assert 1000 < np.ptp(case.gt[:, 2]) < 2300  # a human height in mm


def test_partial_scan_is_one_sided(anny):
    full = synth.body_case(6, synth.SynthOptions(kind="points", n_points=20000))
    part = synth.body_case(6, synth.SynthOptions(kind="partial", n_points=20000))
    assert len(part.scan.points) < len(full.scan.points)
    np.testing.assert_allclose(part.gt, full.gt)


def test_booth_scan_misses_soles_top_and_occluded_parts(anny):
    """A booth scan (8 horizontal cameras around the body) covers the body all round, as a full scan,
    but not the soles or the top of the head (surfaces facing down or up), where a full scan does; the
    sides it sees all round."""
    from scipy.spatial import cKDTree

    from meshreg import body, geometry
    from meshreg.methods.hybrid import one_sidedness

    opts = dict(n_points=20000, noise_mm=0.0)
    full = synth.body_case(9, synth.SynthOptions(kind="points", **opts))
    booth = synth.body_case(9, synth.SynthOptions(kind="booth", **opts))
    np.testing.assert_allclose(booth.gt, full.gt)
    assert len(booth.scan.points) == 20000 and one_sidedness(booth.scan.normals) < 0.1
    up_or_down = lambda c: int((np.abs(c.scan.normals[:, 2]) > 0.95).sum())  # soles, top of the head, shoulders
    assert up_or_down(full) > 200 and up_or_down(booth) == 0
    gt = booth.gt
    side = np.abs(geometry.vertex_normals(gt, body.faces())[:, 2]) < 0.3  # what the cameras face
    assert (cKDTree(booth.scan.points).query(gt[side])[0] < 0.01).mean() > 0.9


def test_remeshed_has_other_topology(anny):
    case = synth.body_case(7, synth.SynthOptions(kind="mesh"))
    assert case.scan.is_mesh and len(case.scan.points) != 13718


def test_clutter_and_landmarks(anny):
    case = synth.body_case(8, synth.SynthOptions(kind="points", n_points=10000, floor=True, stray=100, n_landmarks=24))
    assert len(case.scan.points) > 10000 + 100
    assert len(case.landmarks) == 24
    idx = np.array([l["vertex"] for l in case.landmarks])
    pts = np.array([l["point"] for l in case.landmarks])
    assert np.linalg.norm(pts - case.gt[idx], axis=1).max() < 0.03


def test_cleaning_removes_floor_and_stray(anny):
    from meshreg.prepare import make_frame, prepare_target

    case = synth.body_case(9, synth.SynthOptions(kind="points", n_points=20000, floor=True, stray=200))
    tg = prepare_target(case.scan, make_frame(case.scan))
    assert tg.removed["floor"] > 5000
    assert tg.removed["stray"] >= 150
    assert tg.points[:, 2].min() > case.gt[:, 2].min() - 0.005


def test_floor_is_found_under_stray_points_and_takes_only_the_soles_last_millimetres(anny):
    """Stray points below the floor (here 10% of the scan, in a box 30 cm larger than the body)
    once hid it (nothing was removed, and the fit went 4.6 -> 25.9 mm on an everyday pose); a floor
    tilted 2 degrees is a plane too; the cut once took the bottom 43 mm of the feet with it."""
    from scipy.spatial import cKDTree

    from meshreg.prepare import make_frame, prepare_target
    from meshreg.scan import Scan

    t = np.radians(2.0)
    tilt = np.array([[1, 0, 0], [0, np.cos(t), -np.sin(t)], [0, np.sin(t), np.cos(t)]])
    for seed, floor, rot in ((9, True, np.eye(3)), (10, True, tilt), (11, False, np.eye(3))):
        case = synth.body_case(seed, synth.SynthOptions(kind="points", n_points=20000, floor=floor, stray=2000,
                                                        wideness=0.5, yaw_deg=None))
        scan = Scan(points=case.scan.points @ rot.T, normals=case.scan.normals @ rot.T)
        tg = prepare_target(scan, make_frame(scan))
        if not floor:
            assert tg.removed["floor"] == 0
            continue
        assert tg.removed["floor"] > 15000  # the synthetic floor has ~20k points
        feet = case.gt[case.gt[:, 2] < case.gt[:, 2].min() + 0.05] @ rot.T
        _, near = cKDTree(tg.points).query(feet, distance_upper_bound=0.01)
        kept = near < len(tg.points)
        sole = feet[:, 2] < np.quantile(feet[:, 2], 0.1)
        assert kept[~sole].mean() > 0.97  # the feet stay, all but their bottom few millimetres
        low = tg.points[:, 2] < feet[:, 2].min() - 0.01
        assert low.sum() < 0.002 * len(tg.points)  # nothing of the floor (or below it) is left


def test_families():
    v, f = synth.ellipsoid((0.29, 0.12, 0.12))
    np.testing.assert_allclose(np.ptp(v, axis=0) / 2, [0.29, 0.12, 0.12], rtol=1e-6)
    mv, mf = synth.metaballs(0)
    assert len(mv) > 100 and mf.shape[1] == 3
    c = synth.ellipsoid_case(0)
    assert c.gt.shape == v.shape


def test_visible_from_is_a_z_buffer():
    """Of two spheres one behind the other, the camera sees the near one's facing half (all but
    its grazing rim) and nothing of the far one's; the view need not be horizontal."""
    from meshreg import geometry

    rng = np.random.default_rng(0)
    n = rng.normal(size=(4000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    for view in (np.array([1.0, 0.0, 0.0]), np.array([0.6, 0.0, 0.8])):
        pts = np.vstack([n * 0.1 + 0.5 * view, n * 0.1 - 0.5 * view])  # near sphere first
        seen = geometry.visible_from(pts, np.vstack([n, n]), view, *geometry.view_axes(view), 0.01)
        near, far = seen[:4000], seen[4000:]
        assert not far.any()
        assert near[n @ view > 0.5].all() and not near[n @ view < 0].any()


def test_a_pinhole_camera_sees_less_than_a_hemisphere():
    """A pinhole camera (``SynthOptions.camera_m``) sees a sphere's cap that faces its eye, which near the
    sphere is less than the half facing its direction (an orthographic camera's), and nothing of a sphere
    behind it, though rays reach past the near sphere's rim."""
    rng = np.random.default_rng(0)
    n = rng.normal(size=(20000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    r, d = 0.2, 0.6  # a sphere of 20 cm seen from 60 cm: the cap within acos(r / d) = 70.5 degrees of the eye
    pts = np.vstack([n * r, n * r - [1.0, 0.0, 0.0]])  # a second sphere 1 m behind the first, along the gaze
    seen = synth.visible_from_point(pts, np.vstack([n, n]), np.zeros(3), 0.0, d, pixel=0.02)
    near, far = seen[:20000], seen[20000:]
    eye = np.array([d, 0.0, 0.0])
    facing = np.einsum("nd,nd->n", n, eye - n * r) / np.linalg.norm(eye - n * r, axis=1)
    assert not far.any()
    assert near[facing > 0.3].mean() > 0.97 and not near[facing < 0].any()
    assert 0.25 < near.mean() < (1 - r / d) / 2  # within the cap, (1 - cos 70.5) / 2 of the sphere (orthographic: 1 / 2)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_a_scans_camera_is_found_pinhole_or_orthographic(dtype):
    """``geometry.camera_of`` with the scan's points: two spheres 0.9 m above and below a pinhole camera's axis (a head
    and feet) seen by it from 2 m get an eye near there (the camera sees past their horizontal rims: many seen points
    face away from an orthographic camera's gaze, none from the eye); the halves an orthographic camera sees get none;
    either way the view is the mean normal's."""
    from meshreg import api, geometry, prepare

    rng = np.random.default_rng(0)
    n = rng.normal(size=(20000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    n = np.vstack([n, n])
    pts = n * 0.1 + np.repeat([[0.0, 0.0, 0.9], [0.0, 0.0, -0.9]], 20000, axis=0)
    eye = np.array([0.0, -2.0, 0.0])  # the body's centre 2 m in front of it, along -y
    pinhole = synth.visible_from_point(pts, n, np.zeros(3), -90.0, 2.0, pixel=0.01)
    ortho = synth.visible_from(pts, n, -90.0, pixel=0.01)
    for seen, found in ((pinhole, True), (ortho, False)):
        p, nn = pts[seen].astype(dtype), n[seen].astype(dtype)
        cam = geometry.camera_of(nn, p)
        assert np.allclose(cam.view, geometry.camera_of(nn).view) and cam.view[1] < -0.99
        assert (cam.eye is not None) == found, cam.eye
        if found:
            assert abs(np.linalg.norm(cam.eye - p.mean(axis=0)) - np.linalg.norm(eye - p.mean(axis=0))) < 0.3, cam.eye
            assert np.array_equal(cam.sees(pts, n, 0.01), geometry.visible_from(pts, n, *cam[:3], 0.01, eye=cam.eye))
    assert geometry.camera_of(n[pinhole]).eye is None  # without its points: orthographic, as before
    target = prepare.target_from_points(pts[pinhole], n[pinhole])  # found once, on the target: the report's entry
    assert target.camera is target.camera and np.array_equal(target.camera.eye, geometry.camera_of(n[pinhole], pts[pinhole]).eye)
    report = api.camera_report(target)
    assert report["kind"] == "pinhole" and abs(report["eye_distance_m"] - 2.0) < 0.3 and not report["given"], report
    target = prepare.target_from_points(pts[ortho], n[ortho])
    assert api.camera_report(target) == {"kind": "orthographic"}


def test_a_depth_views_camera_sees_what_the_scan_shows(anny):
    """On a depth camera's view of a body (2 m away), the estimated pinhole camera says the truth's vertices it sees
    lie on the scan's points more often than an orthographic camera's (measured: 0.2-16.7% of those seen more than
    15 mm from every point orthographic, 0.1-6.8% pinhole; BENCHMARKS "Session 50")."""
    from scipy.spatial import cKDTree

    from meshreg import body, geometry
    from meshreg.anny_fit import VIEW_PIXEL
    from meshreg.synth import SynthOptions, body_case

    case = body_case(6031, SynthOptions(kind="partial", wideness=0.35, yaw_deg=None, noise_mm=3.0, n_points=20_000,
                                        camera_m=2.0))
    far = cKDTree(case.scan.points).query(case.gt)[0] > 0.015
    normals = geometry.vertex_normals(case.gt, body.faces())
    cam = geometry.camera_of(case.scan.normals, case.scan.points)
    assert cam.eye is not None
    off = lambda camera: far[camera.sees(case.gt, normals, VIEW_PIXEL)].mean()
    assert off(cam) < 0.5 * off(geometry.Camera(*cam[:3])), (off(cam), off(geometry.Camera(*cam[:3])))


def test_a_dense_noisy_mesh_scan_gets_its_surfaces_normals(anny):
    """A mesh scan's normals are the PCA of its samples, on the side of its smoothed vertex normals
    (``prepare.MESH_NORMALS``): on a dense scanner's mesh (``mesh_detail`` 3: triangles ~1.4 mm across under
    3 mm noise) the faces' own normals are far off the body's surface and nearly as often inward as
    outward; the PCA's are near it and outward."""
    from scipy.spatial import cKDTree

    from meshreg import body, geometry, prepare
    from meshreg.prepare import make_frame, prepare_target

    case = synth.body_case(7300, synth.SynthOptions(kind="mesh", noise_mm=3.0, mesh_detail=3, wideness=0.35))
    assert len(case.scan.faces) > 400_000
    tg = prepare_target(case.scan, make_frame(case.scan))
    truth_n = geometry.vertex_normals(case.gt, body.faces())
    _, near = cKDTree(case.gt).query(tg.points)
    angle = lambda n: np.degrees(np.arccos(np.clip(np.einsum("nd,nd->n", n, truth_n[near]), -1, 1)))
    faces_n = geometry.face_normals(case.scan.points, case.scan.faces)
    _, fid = cKDTree(case.scan.points[case.scan.faces].mean(1)).query(tg.points)
    assert prepare.MESH_NORMALS == "pca"
    assert np.median(angle(tg.normals)) < 25.0 and np.median(angle(faces_n[fid])) > 60.0  # measured 19 and 84 degrees
    # the side: out of the body on 91% (the truth's nearest vertex is itself on the wrong side for ~3%),
    # where the faces' are on 55%
    assert np.mean(angle(tg.normals) < 90.0) > 0.85 and np.mean(angle(faces_n[fid]) < 90.0) < 0.7


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_a_wall_behind_a_depth_view_goes_and_a_floor_names_the_up_axis(anny, dtype):
    """A wall 1 m behind the body that a depth camera sees (2 x 2.2 m, 8,000 points) is removed whole and nothing of
    the body with it (once it was taken for the body: 507 mm V2V); the floor it sees, in the camera's own frame
    (y down), is removed with it and names -y, never y, as the up axis to try."""
    from meshreg.prepare import floor_axes, make_frame, prepare_target, up_candidates, up_rotation
    from meshreg.scan import Scan

    case = synth.body_case(12000, synth.SynthOptions(kind="partial", n_points=20000, camera_m=2.0, noise_mm=3.0,
                                                      normals=False, floor=True, yaw_deg=None))
    rng = np.random.default_rng(0)
    eye, centre = np.asarray(case.meta["camera_eye"]), case.gt.mean(0)
    ahead = (centre - eye) * [1, 1, 0] / np.linalg.norm((centre - eye)[:2])
    wall = centre + ahead + rng.uniform(-1, 1, (8000, 1)) * np.cross([0, 0, 1.0], ahead)
    wall[:, 2] = case.gt[:, 2].min() + rng.uniform(0, 2.2, 8000)
    camera = up_rotation("-y").T  # world z-up -> the camera's frame, y down
    scan = Scan(points=(np.vstack([case.scan.points, wall]) @ camera.T).astype(dtype))
    tg = prepare_target(scan, make_frame(scan, "m", "-y"))
    assert tg.removed["floor"] > 5000 and tg.removed.get("walls", 0) >= 7900, tg.removed
    assert np.abs((tg.points - centre - ahead) @ ahead).min() > 0.2  # no wall point is left
    assert np.linalg.norm(tg.points - centre, axis=1).max() < 1.2  # nor floor
    z_read = prepare_target(scan, make_frame(scan, "m", "z"))  # read z-up: floor and wall go as walls
    assert z_read.walls is not None and sum(map(len, z_read.walls)) > 20000
    assert floor_axes(z_read.points, z_read.walls) == ["-y"]
    assert "-y" in up_candidates(z_read.points, walls=z_read.walls) and "y" not in up_candidates(z_read.points, walls=z_read.walls)
    bare = synth.body_case(12001, synth.SynthOptions(kind="partial", n_points=20000, camera_m=2.0, noise_mm=3.0))
    assert "walls" not in prepare_target(bare.scan, make_frame(bare.scan)).removed
