"""Which parts of a fit the scan measured: a vertex is covered where a scan point lies near it.

A scan that misses part of the body (a hand outside the scanner's volume, the side a single view does
not see, the soles on a booth's floor) leaves the fit there to the body model and the method's priors:
those vertices are placed, not measured, and their error can be anything (measured on 22 cut full scans:
BENCHMARKS "Session 33"). The report's ``coverage`` says how much of the fit, and of each body part,
the scan covers, so that a user knows which part of a good score is a guess.

A vertex is covered when the nearest target point lies within ``cover_distance``: ``COVER_MIN``, or on
sparse scans ``COVER_SPACING`` times the scan's point spacing (the median distance to a point's 8th
nearest neighbour), so that the gaps between the points of a sparse scan do not count as missing parts
(measured on the truth of the case sets' scans: every vertex of the 24 full scans covered at 2 cm; on
2,000-point scans, 8th-neighbour distance 42-46 mm, 1.3-2.5% uncovered at 3 cm and at most 0.2% at that spacing).
Where two parts that are not joined touch (a hand on the head), or one lies inside another (a guessed hand laid
into the torso), a scan point cannot say which of them it measures: with the template's parts and faces, a vertex
within ``CONTACT`` of a vertex of a part not joined to its own (no shared edge) is not covered either (measured on
the truth of 72 full scans of 5 case sets: at most 0.2% of the vertices, but 11.5% on sparse 7110, its hands on
its head; on the fits of cut scans 9202 and 9203, 97% of the guessed right hand, which lay in the body, on
points of other parts; BENCHMARKS "Session 33"). A fit far off its points leaves its limb uncovered too, but then
scan points go unexplained and ``fit_quality`` flags it; a limb fitted onto the points of a part it is joined to
(a forearm on its upper arm) counts as covered.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

COVER_MIN = 0.03  # metres: a vertex with a scan point within this is covered
COVER_SPACING = 1.0  # ... or within this many times the scan's point spacing (8th-neighbour distance), if larger
CONTACT = 0.02  # metres: a vertex this near a vertex of a part not joined to its own is in contact (not covered)
SPACING_SAMPLE = 3000  # points whose 8th-neighbour distance estimates the spacing
NOTE_SHARE = 0.3  # the command line names the parts of a full scan's fit uncovered at least this much ...
NOTE_TOTAL = 0.02  # ... where at least this share of the whole fit is uncovered
HIDDEN_SHARE = 0.9  # ... and of a single view's fit, the parts uncovered at least this much (out of sight)


def cover_distance(points: np.ndarray, tree: cKDTree | None = None, unit: float = 1.0) -> float:
    """How near a scan point (N, 3) must lie for a vertex to count as covered, in the points' units
    (``unit``: metres per unit; ``tree`` a cKDTree of ``points``)."""
    if len(points) < 9:
        return COVER_MIN / unit
    tree = tree or cKDTree(points)
    sample = points[:: max(1, len(points) // SPACING_SAMPLE)]
    d, _ = tree.query(sample, k=9)
    return max(COVER_MIN / unit, COVER_SPACING * float(np.median(d[:, 8])))


def covered(vertices: np.ndarray, points: np.ndarray, tree: cKDTree | None = None, unit: float = 1.0,
            parts: np.ndarray | None = None, faces: np.ndarray | None = None) -> np.ndarray:
    """(V,) bool: the vertices (V, 3) with a scan point (N, 3) within :func:`cover_distance` and, given the
    template's ``parts`` (V,) and ``faces`` (F, 3), not in contact with a part not joined to their own
    (:func:`in_contact`); ``unit``: metres per unit of both (a registration's ``units``:
    ``meshreg.prepare.UNIT_SCALE``), ``tree`` a cKDTree of ``points``."""
    tree = tree or cKDTree(points)
    d, _ = tree.query(vertices, workers=-1)
    ok = d <= cover_distance(points, tree, unit)
    if parts is not None and faces is not None:
        ok &= ~in_contact(vertices, parts, faces, unit)
    return ok


def joined(parts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(K, K) bool: parts (V,) of indices 0..K-1 that share an edge of ``faces`` (F, 3), each joined to itself."""
    k = int(parts.max()) + 1
    out = np.eye(k, dtype=bool)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    out[parts[e[:, 0]], parts[e[:, 1]]] = True
    return out | out.T


def in_contact(vertices: np.ndarray, parts: np.ndarray, faces: np.ndarray, unit: float = 1.0) -> np.ndarray:
    """(V,) bool: the vertices (V, 3) within ``CONTACT`` of a vertex of a part not joined to their own
    (:func:`joined`); ``unit``: metres per unit."""
    link = joined(parts, faces)
    out = np.zeros(len(vertices), dtype=bool)
    for k in np.unique(parts):
        mine, others = parts == k, ~link[k][parts]
        if others.any():
            d, _ = cKDTree(vertices[others]).query(vertices[mine], workers=-1)
            out[mine] = d * unit < CONTACT
    return out


def coverage(vertices: np.ndarray, points: np.ndarray, parts: np.ndarray | None = None, part_names=(),
             faces: np.ndarray | None = None) -> dict:
    """The report's ``coverage`` of a fit (V, 3) by target points (N, 3), both canonical metres:
    ``covered_share`` of its vertices (:func:`covered`; with ``faces`` (F, 3), parts in contact are not covered),
    ``distance_mm`` (:func:`cover_distance`) and, with ``parts`` (V,) indices into ``part_names``, ``parts``:
    each part's covered share."""
    tree = cKDTree(points)
    ok = covered(vertices, points, tree, parts=parts, faces=faces)
    out = {"covered_share": round(float(ok.mean()), 4), "distance_mm": round(1000.0 * cover_distance(points, tree), 1)}
    if parts is not None:
        out["parts"] = {n: round(float(ok[parts == k].mean()), 3) for k, n in enumerate(part_names) if (parts == k).any()}
    return out


def uncovered_parts(cov: dict, share: float = NOTE_SHARE) -> list[tuple[str, float]]:
    """[(part, uncovered share)] of a ``coverage`` record, those uncovered at least ``share``, most first."""
    rows = [(n, 1.0 - c) for n, c in cov.get("parts", {}).items() if 1.0 - c >= share]
    return sorted(rows, key=lambda r: -r[1])


def note(cov: dict, single_view: bool) -> str | None:
    """The command line's one-line note on what the scan did not measure, or None where it measured
    (nearly) all of the fit: on a full scan the parts uncovered at least ``NOTE_SHARE``, on a single view
    (whose far side is never covered) those at least ``HIDDEN_SHARE``: a limb out of sight, the views' misses
    (BENCHMARKS "Session 33")."""
    missing = 1.0 - cov.get("covered_share", 1.0)
    if missing < NOTE_TOTAL:
        return None
    parts = uncovered_parts(cov, HIDDEN_SHARE if single_view else NOTE_SHARE)[:4]
    what = f"{100 * missing:.0f}% of the fit"
    if single_view:
        what += ", the side the view does not see" + ("; out of sight: " if parts else "") + ", ".join(f"{100 * s:.0f}% of the {n}" for n, s in parts)
    elif parts:
        what += ": " + ", ".join(f"{100 * s:.0f}% of the {n}" for n, s in parts)
    return (f"note: the scan does not measure {what} (no points within {cov['distance_mm']:.0f} mm, or a part lying on another);"
            " there the fit is placed by the body model (report: coverage)")
