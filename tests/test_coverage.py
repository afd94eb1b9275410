"""The report's coverage: which parts of a fit the scan measured."""
import numpy as np
import pytest

from meshreg import coverage


def _sphere_points(n, rng):
    p = rng.normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def test_a_vertex_is_covered_where_a_point_lies_near_it(rng):
    """On a sphere of 0.3 m radius (a body's area) sampled densely, every vertex is covered but those of the cap
    the scan lacks; the distance is ``COVER_MIN`` there, and grows with the spacing of a sparse scan so that its
    gaps are not counted as missing (the same sphere at 60 points: all covered)."""
    verts = 0.3 * _sphere_points(2000, rng)
    pts = 0.3 * _sphere_points(40_000, rng)
    cut = pts[pts[:, 2] < 0.24]
    assert coverage.cover_distance(pts) == coverage.COVER_MIN
    ok = coverage.covered(verts, cut)
    assert not ok[verts[:, 2] > 0.28].any() and ok[verts[:, 2] < 0.23].all()
    np.testing.assert_array_equal(coverage.covered(1000 * verts, 1000 * cut, unit=0.001), ok)  # in mm, the same
    sparse = 0.3 * _sphere_points(60, rng)
    assert coverage.cover_distance(sparse) > 0.1 and coverage.covered(verts, sparse).all()


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_coverage_names_the_part_a_cut_scan_lacks(anny, dtype):
    """A full scan of an Anny body with its left hand cut away (the points beyond the wrist removed): judged on the
    body itself, every part is covered but the left hand (and the end of the left forearm); the note names the hand,
    and says nothing on the uncut scan. A single view's note speaks of the side it does not see."""
    from meshreg import body
    from meshreg.synth import SynthOptions, body_case

    case = body_case(3, SynthOptions(kind="points", wideness=0.0, yaw_deg=0.0, noise_mm=3.0, n_points=30_000))
    gt, pts = case.gt.astype(dtype), case.scan.points.astype(dtype)
    parts, names = body.vertex_sided_parts(), body.SIDED_PART_NAMES
    hand = parts == names.index("left hand")
    wrist = gt[hand, 0].min()  # the left hand lies at +x, the rest pose's arms held out
    cut = pts[pts[:, 0] < wrist]
    full = coverage.coverage(gt, pts, parts, names)
    assert full["covered_share"] == 1.0 and set(full["parts"]) == set(names)
    assert coverage.note(full, single_view=False) is None
    cov = coverage.coverage(gt, cut, parts, names)
    assert cov["parts"]["left hand"] < 0.2 and cov["parts"]["right hand"] == 1.0
    assert all(cov["parts"][n] == 1.0 for n in names if n not in ("left hand", "left arm"))
    assert coverage.uncovered_parts(cov)[0][0] == "left hand"
    line = coverage.note(cov, single_view=False)
    assert line.count("\n") == 0 and "of the left hand" in line and "right" not in line, line
    assert "does not see" in coverage.note(cov, single_view=True)
    # a guessed hand laid into the torso lies on scan points, but on the torso's: not covered
    torso = gt[parts == names.index("torso")]
    laid = gt.copy()
    laid[hand] += torso[np.argmin(torso[:, 1])] - gt[hand].mean(0)  # its centre on the belly (the front is -y)
    near = coverage.covered(laid, pts)  # the scan's points alone say it is covered
    assert near[hand].mean() > 0.9
    inside = coverage.coverage(laid, pts, parts, names, body.faces())
    assert inside["parts"]["left hand"] < 0.4 and inside["parts"]["torso"] > 0.8, inside  # its back stands 2-3 cm off
    assert "of the left hand" in coverage.note(inside, single_view=False)
    assert coverage.coverage(gt, pts, parts, names, body.faces())["covered_share"] > 0.998  # its own pose: 0.04% in contact
