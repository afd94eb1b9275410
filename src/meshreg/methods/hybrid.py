"""The hybrid method for the Anny template: LVD, then Anny's parametric fit, then NICP.

1. LVD predicts every vertex (and a confidence) on the scan; when the body explaining it
   (step 2) fits the scan poorly, again on the scan turned 180 degrees about the vertical
   (test-time augmentation: LVD's typical failure is a front/back or left/right confusion,
   which the turned view often does not share); and, when the refined body (step 3) still
   explains the scan badly, on the scan turned 90 and 270 degrees. Where the scan has clusters kept apart
   from its main surface (:attr:`meshreg.prepare.Target.apart`: a body part a single view shows apart, or an
   object beside the body), the first view runs on all points and on the main surface alone, and the input
   whose body (step 2) explains the scan better is LVD's for every view (``lvd_points`` in the report; measured:
   a held-out arms-up view 47.6 mm without its hand's points, 6.4 with them; a full scan with a ball 60 cm
   beside it 442.3 mm with the ball's points, 2.3 without; BENCHMARKS "Session 38").
2. Each prediction is explained by Anny's pose and phenotype (:mod:`meshreg.anny_fit`,
   confidence-weighted, robust): a body model cannot follow LVD's local errors. Views asked at once are
   explained on both cores (:func:`meshreg.parallel.map_tasks`, the same bodies to the bit); on a single view,
   whose whole-body score nearly always asks for the turned view, that view is explained beside the first.
3. The better-explaining body (``fit_score`` on the scan) is refined on the scan's surface
   (ICP rounds on the parametric body; on a full scan ``FULL_SCAN_REFINEMENT``: 24 rounds, point to
   plane both ways, the robust scale and reach annealed, L-BFGS on variables scaled so that each moves
   the body about alike (``scan_precondition``) and keeping its curvature pairs from round to round once
   the annealing ends (``scan_keep_curvature``), a bone the scan misses relaxing toward rest
   (``scan_unseen_rest``: a hand cut off by the scanner's volume) and a body vertex beyond the scan's
   border not matched to its rim (``scan_drop_border``: a forearm through the cut is not dragged back
   onto it, folding the arm), which brings it much nearer the truth than 12
   rounds matched point to point one way did; on a single-view scan, :func:`one_sidedness`
   (``SINGLE_VIEW_REFINEMENT``: 20 rounds, preconditioned), only points whose normals agree are
   matched, and only the body's vertices the scan's camera could see). On a
   single view bodies are compared by :func:`meshreg.api.view_score` (the seen part of the body), not
   ``fit_score``, which there rewards bringing the unseen side near the seen points.
4. On every full scan the body is tried facing the other way (``FLIP``, see below), and the legs, and the
   arms, swapped left for right (``SWAPS``: refined
   this far, a body with crossed legs explains the scan almost as well as the truth: ``fit_score`` 8.9
   against 5.4 mm on a held-out scan, under every threshold); where a swap is kept, a lower leg,
   forearm or whole arm put back at rest is tried next (``RESETS``: uncrossed, a knee is often bent the wrong way),
   on the swapped body and on the body before the swap, the better-scoring kept (a knee folded the wrong
   way can let swapped legs explain the scan better than the body, yet worse than the body with the knee
   reset); where none is kept and the body scores above ``HEAD_REPAIR_SCORE``, the resets of its limbs
   turned far from rest (``RESET_MIN_DEG``) are tried on it; where the body then still leaves a limb's worth of the
   scan's points unexplained (``UNEXPLAINED_REPAIR_SHARE``), the repair's resets, exchanges and reaches
   (``LOCAL_STAGES``, up to ``LOCAL_PASSES`` passes: a forearm fitted onto the face scored 8.8 mm; BENCHMARKS "Session 41";
   both arms fitted as mirror "V"s, one exchanged a pass, "Session 45").
   If the refined body still explains a full
   scan poorly (``REPAIR_SCORE``), it is repaired
   (:func:`repair_limbs`): first the facing flipped (``FLIP``: LVD's gross failures on wide poses
   put the body front-to-back; measured on 18 wide scans, 464.5 -> 25.2, 397.1 -> 10.9 and 323.4 ->
   67.8 mm) or, the better of the two, its upper body alone turned round (``UPPER_FLIP``: the confusion above the hips
   only; measured on fresh wide 8004, 254.2 -> 1.9 mm, BENCHMARKS "Session 31"), then the legs, or the arms,
   swapped left for right (crossed limbs), then a lower leg, forearm, whole
   arm or hand put back at rest (a knee or elbow bent the wrong way; an arm fitted far from its place: measured on
   fresh wide 8002, 109.2 -> 7.9 mm, BENCHMARKS "Session 20"; a hand bent at the wrist onto the body or a leg: held-out
   9909, 16.8 -> 2.2 mm, "Session 37"), then an arm's elbow and hand exchanged (``EXCHANGES``: a bent arm fitted as its
   mirror "V", the elbow where the truth's hand is; held-out hands on hips, "Session 40"; its hand put at rest on the new
   forearm, "Session 47"), then a whole arm or leg pointed at the scan's
   points the body leaves unexplained within its reach (``REACHES``: a limb fitted far from its points, held
   there by the points it lies on; unseen wide 8203, BENCHMARKS "Session 32"), then the neck and head turned the other way
   (``HEAD_MIRROR``) or put back at rest (``HEAD_STAGE``), again while a pass keeps a move; a move
   that explains the scan better (by ``REPAIR_MIN_GAIN``) replaces the body, and in the first pass a
   move quick-ranked within ``REPAIR_SLACK`` of the body is refined fully to see. From ``HEAD_REPAIR_SCORE`` up to
   ``REPAIR_SCORE`` the head stage runs after the swaps, alone (measured on 18 wide scans: 31.6 -> 7.3, 24.3 -> 9.4,
   25.2 -> 15.1 mm, where the fitted head was turned 37-39 degrees the wrong way; on everyday full
   scans 5.0 -> 3.0 and 6.4 -> 4.2 mm; 3-5 s more). Not on single views, where ``fit_score`` cannot see
   the unseen side (measured: a leg swap chosen there went 24.5 -> 179.6 mm); there (``SINGLE_VIEW_STAGES``) the first
   move is the facing flipped (``FLIP``, judged by ``view_score``: a body fitted facing the other way explains the seen
   side worse; fresh single view 9406 385.8 -> 8.2 mm, BENCHMARKS "Session 39"; refined however it scores as built,
   ``SINGLE_VIEW_ANY_START``: held-out hands behind the head 182.0 -> 19.9 mm, "Session 41"), then the neck and
   head put back at rest (``HEAD_RESET``): LVD is weakest on views from behind, and the fitted
   head turns 30-60 degrees with its errors (measured on 24 single views: 15 better, by up to
   57 mm, one 2.6 mm worse, mean 42.4 -> 35.8 mm; ``limb_repairs`` in the report names it), then a
   forearm or a whole arm put back at rest (``SINGLE_VIEW_RESETS``, judged by ``view_score``: a forearm fitted
   out of the camera's sight where the scan shows it elsewhere; measured on 24 orthographic and 24 depth-camera
   views: 11 better, by 1.3-48.6 mm, none worse; 5-7 s more a view), then a limb pointed at the seen points the body
   leaves unexplained (``REACHES``; measured on the same 48 views: one kept, depth 6531 34.2 -> 12.6 mm, the rest the same),
   then, kept only if it explains the view better by ``REPAIR_MIN_GAIN``, an arm fitted as the other one mirrored across the
   body's midplane (``MIRRORED_ARMS``, :func:`mirrored_arm_move`: a view sees one arm well and the far one hardly, and many
   stances hold the arms alike; measured on the 16 stance views: arms crossed 69.9 -> 28.2 and 60.7 -> 7.9 mm, hands on hips
   75.0 -> 56.4, bending 29.1 -> 11.7, hands behind the head 13.9 -> 6.4, the other 11 the same; BENCHMARKS "Session 54").
   Where the head's or a limb's reset explains the view about as well as the best (``SINGLE_VIEW_TIE``), the one taking
   the body farthest toward rest is kept: the view does not see where an unseen arm is, and an arm fitted onto the
   head's points or raised out of sight was the worst views' error (dev 6231: its left hand 481 mm off; 72.4 -> 31.5 mm).
   A full scan's repaired body that still scores above ``PHENOTYPE_RESTART_RELATIVE`` times what a perfect fit of it
   would (:func:`meshreg.api.relative_score`) is refined again from the mean phenotype, its pose kept (:func:`phenotype_restarted`:
   a child fitted as a short old adult, held-out walking mesh 11002, 16.69 -> 1.40 mm; BENCHMARKS "Session 45").
   Where the repair exchanged an arm's elbow and hand, that hand is then put at rest and the body refined fully, kept if
   it explains the scan better by ``REPAIR_MIN_GAIN`` (:func:`hands_rested`: the refinement can bend the wrist onto the
   hip again; held-out hands on hips 11026 18.85 -> 12.17 mm, booth 10101 17.03 -> 7.97; BENCHMARKS "Session 46").
   The repaired body (of a full scan or a single view) is then refined ``FREED_ROUNDS`` rounds more in wider joint limits
   (:func:`limits_freed`, ``FitOptions.freed_limits``): its elbows free to bend within a second box about their own
   hinge (the box of :mod:`meshreg.poses` cannot flex an elbow as a human one bends past ~30 degrees), its shoulders,
   spine and hips in wider boxes; kept if it explains the scan better (measured on the 16 aimed stances: the elbows'
   box alone, arms crossed 4.26 -> 2.24 and 4.12 -> 2.36 mm, hands on hips 4.14 -> 2.72; the same 8 rounds in the
   box of :mod:`meshreg.poses` 4.26, 4.04, 4.08; BENCHMARKS "Session 43"; with the wider boxes too, mean 3.33 -> 3.01
   mm, "Session 44"; on single views, judged by ``view_score``: single 13.19 -> 12.91, stance views 30.22 -> 29.53,
   "Session 44"). Only there: in every fit the elbows' wider box let LVD's start fold an elbow onto the body (arms
   crossed 4.26 -> 33.78 mm).
5. NICP, started from that posed body with its stiffest levels skipped, brings it onto the surface.
6. If even the best body explains the scan badly (``FALLBACK_SCORE``), or the fitted pose is
   close to rest (``MILD_POSE_DEG``: there NICP alone from the rest template needs no twist of
   the limbs found and is often more exact) and, on a full scan, the fit explains it less well than
   ``MILD_FALLBACK_SCORE`` (measured on the 14 near-rest full scans of the case sets: on the 10 under
   it NICP alone won once, by 0.6% on fit_score, and was 0.6 mm farther from the truth; BENCHMARKS
   "Session 20"), NICP alone runs too and the better fit wins. On a
   single-view scan ``fit_score`` cannot see NICP slide the unseen side, so there NICP alone wins
   only where it barely moved the template (``SINGLE_VIEW_MAX_MOVE``: the body stands near rest)
   and explains the scan about as well.
7. On a full scan whose result is ``suspect`` (:func:`meshreg.api.fit_quality`), steps 3-6 run again
   with L-BFGS started afresh every round (session 20's refinement: on bodies far off the kept
   curvature converges elsewhere, not always nearer; measured on 71 full scans, BENCHMARKS "Session 21"),
   and the first run's repaired body is tried facing the other way and with its legs, and its arms, swapped,
   each refined fully (:func:`moves_refined_fully`: the repair's quick ranking can hide a move that explains
   the scan far better), then the resets and the limbs pointed at the unexplained points (a result of it that
   is still suspect is dropped); the result explaining the scan
   best is kept (``second_opinion`` in the report). Not where the first result leaves more than ``NOT_A_BODY_SHARE`` of
   the scan's main points unexplained (``fit_quality``'s ``unexplained_share``): no one body explains such a scan (a
   random cloud of points: 64%; the real bodies the second opinion was measured on, LVD lost in every view: 18%).
"""
from __future__ import annotations

import dataclasses
import sys
import time

import numpy as np

from meshreg import parallel
from meshreg.align import Similarity

FALLBACK_SCORE = 0.035  # metres: above this fit_score of the refined body, NICP alone also runs
SKIP_LEVELS = 2  # NICP stiffness levels skipped when starting from the fitted body
FIT_ITERS = (10, 20, 30)
MILD_POSE_DEG = 30.0  # fitted limb rotations all below this: NICP alone also runs, the better fit wins
MILD_FALLBACK_SCORE = 0.012  # metres: ... on a full scan only above this fit_score of the fit (a good fit's, at 3 mm noise: 6-12)
GOOD_FIT = 0.03  # metres: a fit_score of LVD's explained body below this needs no turned view
PARTIAL_SIDEDNESS = 0.3  # one_sidedness above this: a single-view scan
SINGLE_VIEW_MAX_MOVE = 0.025  # metres: on a single view, NICP alone wins only if it moved the template less than this
SINGLE_VIEW_SCORE_SLACK = 1.1  # ... and its fit_score is at most 10% above the Anny path's
# a suspect full scan whose result leaves more than this share of the scan's main points unexplained (the report's
# ``unexplained_share``) gets no second opinion: no one body explains it (a random cloud of points: 64%, 230 s of 407 spent
# on the second opinion; the worst real body, LVD lost in every view, 18%; BENCHMARKS "Session 49")
NOT_A_BODY_SHARE = 0.35
REPAIR_SCORE = 0.015  # metres: above this fit_score of the refined body (full scans), its limbs are repaired
HEAD_REPAIR_SCORE = 0.010  # metres: above this fit_score of the refined body (full scans), its head is repaired
REPAIR_PASSES = 3  # the repair's stages run again while a pass keeps a move, at most this many passes
# the full scans' limb repair (above REPAIR_SCORE): in its first pass a stage's best move is refined fully when its quick
# score is below REPAIR_SLACK times the body's (quick-refined, a reset forearm scores worse than the body refined 24 rounds
# more, and better once refined as far: held-out 5021 51.6 -> 9.4 mm), and in every pass kept only when it then explains
# the scan at least REPAIR_MIN_GAIN (relatively) better (any move refined 24 more rounds gains a little: without it, passes
# of 0.0-0.4% gains; BENCHMARKS "Session 19")
REPAIR_SLACK, REPAIR_MIN_GAIN = 1.1, 0.005
# single views: of the resets (the head, a forearm or a whole arm at rest) quick-ranked within this share of the best score (the
# body's or a move's), the one taking the body farthest toward rest (:func:`rest_gain`) is refined fully and kept if it then explains
# the view within this share of the body's score: the view cannot say where an unseen limb is, and rest is the likelier guess
# (measured on 24 orthographic and 24 depth-camera views: mean 20.11 -> 16.75 and 28.96 -> 23.43 mm, 31 better and 4 worse by
# > 0.3 mm; on 11 held-out views 8 better, 3 worse, a squat's forward arms 52.4 -> 80.2 mm; BENCHMARKS "Session 36")
SINGLE_VIEW_TIE = 0.05
REPAIR_ROUNDS, REPAIR_VERTICES = 6, 3000  # the quick refinement that ranks a repair move (scan rounds, vertices the losses see)
HOPELESS_ROUNDS, HOPELESS_RATIO = 1, 2.0  # a move scoring above this times the body's score after this many quick rounds is dropped
START_HOPELESS = 2.5  # ... and one scoring above this times it as built, before any round (BENCHMARKS "Session 34")
# full scans' refinement (the first and the repair's full ones): 24 rounds, point to plane both ways, the robust scale and
# reach annealed from 10 / 15 cm (measured on 24 full scans: median 6.46 -> 5.79 mm, BENCHMARKS "Session 17"), preconditioned
# (5.79 -> 5.14 mm, median 18.0 -> 12.1 s; with the quick ranking too, as here: "Session 18")
FULL_SCAN_REFINEMENT = dict(scan_rounds=24, scan_plane_both=True, scan_sigma_start=0.1, scan_reach_start=0.15, scan_precondition=True,
                            scan_keep_curvature=True,  # L-BFGS's curvature kept from round to round (BENCHMARKS "Session 21")
                            scan_unseen_rest=1e-3,  # a bone the scan misses (a hand cut off) relaxes toward rest ("Session 23")
                            scan_drop_border=True)  # a vertex beyond the scan's border is not matched to its rim ("Session 24")
# single views' refinement: preconditioned (measured on 24 single views: mean 25.3 -> 22.7 mm, median 20.1 -> 15.6,
# 18 better / 5 worse, BENCHMARKS "Session 18"), 20 rounds instead of 12 (mean 23.4 -> 21.5, 17 better / 4 worse, "Session 22")
SINGLE_VIEW_REFINEMENT = dict(scan_precondition=True, scan_rounds=20)
FREED_ROUNDS = 8  # the repaired body's last refinement, in wider joint limits (limits_freed)
# a full scan's repaired body scoring above this multiple of a perfect fit's score (api.perfect_fit) is refined again from the
# mean phenotype, the pose kept, and the better kept (phenotype_restarted)
PHENOTYPE_RESTART_RELATIVE = 1.1
QUICK_REFINEMENT = dict(scan_plane_both=False, scan_sigma_start=0.0, scan_reach_start=0.0)  # the repair's ranking: matched as before (preconditioned too)
VIEWS = ((0.0,), (180.0,), (180.0, 90.0, 270.0))  # degrees about the vertical, tried in turn while the fit is poor


def one_sidedness(normals: np.ndarray) -> float:
    """How one-sided a scan is: the horizontal length of its mean unit normal (N, 3). About 0.01 on
    a full (closed) scan, 0.6-0.7 on a single-view one, whatever the point density."""
    return float(np.linalg.norm(np.asarray(normals, np.float64).mean(axis=0)[:2]))


def turned(points: np.ndarray, degrees: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points turned about the vertical through their centroid, rotation (3, 3), centre (3,))."""
    a = np.deg2rad(degrees)
    rot = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    c = points.mean(axis=0)
    return (points - c) @ rot.T + c, rot, c


def lvd_view(model, points: np.ndarray, tmpl, degrees: float):
    """LVD on the scan turned by ``degrees``: vertices (V, 3) back in the scan's frame, confidence (V,), info."""
    from meshreg.methods.lvd.infer import predict

    if degrees == 0:
        return predict(model, points, tmpl)
    tp, rot, c = turned(points, degrees)
    v, conf, info = predict(model, tp, tmpl)
    return (v - c) @ rot + c, conf, info


FLIP = "facing flipped"  # the repair's first stage (first pass only): the body facing the other way on the fitted skeleton
UPPER_FLIP = "upper body turned round"  # ... and its rival there: the spine and all above it facing the other way, the legs kept
UPPER_TOP = "spine05"  # the upper body's top bone (the lowest of the spine: all of it, the neck, head and arms lie below it)
SWAPS = ("legs swapped", "arms swapped")  # its second
RESETS = ("lower leg.L at rest", "lower leg.R at rest", "forearm.L at rest", "forearm.R at rest", "arm.L at rest",
          "arm.R at rest", "hand.L at rest", "hand.R at rest")  # its third (the whole leg at rest measured too, session 20: never
# kept, 3-9 s more a scan; a hand at rest since session 37: a wrist bent onto the body or a leg beside it, held-out 9909 16.8 -> 2.2 mm)
SINGLE_VIEW_RESETS = tuple(m for m in RESETS if m.startswith(("forearm.", "arm.")))  # the single views' second stage: the forearms and whole arms at rest (BENCHMARKS "Session 26")
HEAD_RESET = "head at rest"  # the single views' first move: the neck and head (and the eyes) at rest
HEAD_MIRROR = "head turned the other way"  # the neck and head's turn and tilt mirrored left for right
HEAD_STAGE = (HEAD_MIRROR, HEAD_RESET)  # the full scans' last stage, and their only one from HEAD_REPAIR_SCORE up to REPAIR_SCORE
# the repair's fifth stage: a whole arm or leg pointed straight at the scan's points that the body leaves unexplained within
# its reach (a limb fitted far from its points, which no reset puts back: unseen wide 8203, BENCHMARKS "Session 32")
REACHES = ("arm.L to the unexplained points", "arm.R to the unexplained points", "leg.L to the unexplained points",
           "leg.R to the unexplained points")
REACH_CHAIN = {REACHES[0]: ("upperarm01.L", "wrist.L"), REACHES[1]: ("upperarm01.R", "wrist.R"),
               REACHES[2]: ("upperleg01.L", "foot.L"), REACHES[3]: ("upperleg01.R", "foot.R")}  # move -> (top bone, end bone)
REACH_MIN_SHARE = 0.01  # a reach move runs only where at least this share of the scan's points is unexplained within the limb's reach
REACH_MARGIN = 0.1  # metres beyond the limb's length (a hand or foot) that count as within its reach
# the repair's fourth stage: an arm's elbow and hand exchanged (a bent arm fitted as its mirror "V": the upper arm down along the
# body where the truth's forearm comes back to it, the forearm out where the truth's upper arm goes; held-out hands on hips
# 10001, its right hand 320 mm off, BENCHMARKS "Session 40")
EXCHANGES = ("arm.L elbow and hand exchanged", "arm.R elbow and hand exchanged")
EXCHANGE_CHAIN = {EXCHANGES[0]: ("upperarm01.L", "lowerarm01.L", "wrist.L"),
                  EXCHANGES[1]: ("upperarm01.R", "lowerarm01.R", "wrist.R")}  # move -> (top, middle, end bone)
EXCHANGE_MIN_BEND_DEG = 60.0  # ... tried only on an arm the fit bends at least this far (a straight arm exchanged is itself)
# ... and where one was kept, that arm's hand put at rest again after the repair, refined fully (hands_rested)
EXCHANGE_HAND = {EXCHANGES[0]: "hand.L at rest", EXCHANGES[1]: "hand.R at rest"}
STAGES = ((FLIP, UPPER_FLIP), SWAPS, RESETS, EXCHANGES, REACHES, HEAD_STAGE)
# a full scan's body under REPAIR_SCORE that still leaves more than this share of the scan's points unexplained after the swap
# check (:func:`unexplained_mask`) gets the repair's limb stages, LOCAL_STAGES, LOCAL_PASSES passes (held-out arms crossed 10100, BENCHMARKS
# "Session 41")
UNEXPLAINED_REPAIR_SHARE = 0.003
LOCAL_STAGES = (RESETS, EXCHANGES, REACHES)
# ... in up to this many passes: a stage keeps one move a pass, and both arms of hands on hips can be fitted as mirror "V"s
# (held-out hands on hips 10944: both exchanges quick-ranked better than the body, one kept in one pass: 49.75 mm, the left
# hand 293 mm off; two passes: 11.04 mm; a third kept nothing)
LOCAL_PASSES = 2
# the single views' repair: the facing flipped (a body fitted facing the other way: fresh single view 9406 385.8 -> 8.2 mm,
# BENCHMARKS "Session 39"), the head at rest, the forearms and arms at rest, the reaches
SINGLE_VIEW_STAGES = ((FLIP,), (HEAD_RESET,), SINGLE_VIEW_RESETS, REACHES)
# ... the flip refined quickly however it scores as built: fitted to the mirrored skeleton from rest, raised arms come out far
# off (held-out hands behind the head 10201, fitted facing backwards: 182.0 mm; the flip as built 2.7x the body's view_score,
# after one quick round 1.5x, refined fully 0.55x and 22.3 mm V2V; BENCHMARKS "Session 41")
SINGLE_VIEW_ANY_START = (FLIP,)
# the single views' last repair stage (after SINGLE_VIEW_STAGES, kept by REPAIR_MIN_GAIN): an arm fitted as the other one mirrored
# across the body (arms crossed or hands on hips seen from one side: the far arm fitted 175-216 mm off, its hand 375-488, where the
# truth explains the view better; BENCHMARKS "Session 54")
MIRRORED_ARMS = ("arm.L as the right one mirrored", "arm.R as the left one mirrored")
MIRRORED_TOP = {MIRRORED_ARMS[0]: "upperarm01.L", MIRRORED_ARMS[1]: "upperarm01.R"}  # move -> the arm's top bone
SAGITTAL_PAIRS = (("upperarm01.L", "upperarm01.R"), ("upperleg01.L", "upperleg01.R"))  # the joints whose midpoints set the body's midplane
HEAD_BONES = ("neck01", "neck02", "neck03", "head")
RESET_TOP = {"lower leg.L at rest": "lowerleg01.L", "lower leg.R at rest": "lowerleg01.R", "forearm.L at rest": "lowerarm01.L",
             "forearm.R at rest": "lowerarm01.R", "arm.L at rest": "upperarm01.L", "arm.R at rest": "upperarm01.R",
             HEAD_RESET: "neck01", "hand.L at rest": "wrist.L", "hand.R at rest": "wrist.R"}  # reset move -> the top bone it puts at rest


def descendants(bone: str) -> np.ndarray:
    """Indices of ``bone`` and every bone below it in Anny's kinematic tree."""
    from meshreg.anny_data import anny_data

    labels, parents = anny_data().bone_labels, list(anny_data().bone_parents)
    out = {labels.index(bone)}
    for j, p in enumerate(parents):  # parents come before their children
        if p in out:
            out.add(j)
    return np.array(sorted(out))


def facing_turned(params):
    """The body turned 180 degrees about its own vertical axis through its root, the pose at rest."""
    import torch

    from meshreg.rotations import rotmat_to_rotvec, rotvec_to_rotmat

    rot = rotvec_to_rotmat(torch.as_tensor(params.rotation)).numpy() @ np.diag([-1.0, -1.0, 1.0])
    out = dataclasses.replace(params, pose=np.zeros_like(params.pose), rotation=rotmat_to_rotvec(torch.as_tensor(rot)).numpy())
    out.translation = params.translation + params.joints(canonical=True)[0] - out.joints(canonical=True)[0]
    return out


def limb_move(params, name: str, opts, deadline, points: np.ndarray | None = None):
    """The body ``params`` changed by one repair move (None where it does not apply): the facing flipped (``FLIP``: a body facing the
    other way fitted to the fitted skeleton with left and right exchanged, which is where a
    front-to-back confusion of LVD puts the true skeleton), the upper body turned round (``UPPER_FLIP``: the
    spine, neck, head and arms fitted to the fitted skeleton above the hips with left and right exchanged,
    started at rest, the hips and legs kept: LVD confused front and back above the hips alone, the fitted
    upper body twisted round on legs that are right), a swap (the legs', or the arms', vertices
    (V, 3) sent where their mirror vertices are, the pose restarted from a per-bone Procrustes on
    those targets so that no local minimum has to be crossed, then fitted), or a bone and every bone
    below it put back at rest (``RESET_TOP``: a knee or elbow, or with ``HEAD_RESET`` the neck), or
    the neck and head turned the other way (``HEAD_MIRROR``: on wide poses LVD's fitted head is often
    turned as much the wrong way as the truth is the right way), or a limb pointed at the scan's unexplained
    points (``REACHES``, :func:`reach_move`; needs the scan's ``points`` (N, 3), canonical metres)."""
    from meshreg import anny_fit, body

    if name in REACHES:
        return reach_move(params, name, points, opts, deadline)
    if name in EXCHANGES:
        return exchange_move(params, name, opts, deadline)
    if name in MIRRORED_ARMS:
        return mirrored_arm_move(params, name, opts, deadline)
    if name == FLIP:
        target = params.joints(canonical=True)[body.mirror_bones()]
        return anny_fit.fit_joints(facing_turned(params), target, opts, deadline=deadline)
    if name == UPPER_FLIP:  # the fitted upper skeleton with left and right exchanged, the spine and arms started at rest
        upper = descendants(UPPER_TOP)
        joints = params.joints(canonical=True)
        target = joints.copy()
        target[upper] = joints[body.mirror_bones()[upper]]
        start = dataclasses.replace(params, pose=params.pose.copy())
        start.pose[upper] = 0.0
        return anny_fit.fit_joints(start, target, opts, deadline=deadline)
    if name in SWAPS:
        parts, names = body.vertex_parts(), body.PART_NAMES
        group = ("legs", "feet") if name.startswith("legs") else ("arms", "hands")
        sel = np.isin(parts, [names.index(g) for g in group])
        body_v = params.vertices(canonical=True)
        swapped = body_v.copy()
        swapped[sel] = body_v[body.mirror_vertices()[sel]]
        start = dataclasses.replace(params, pose=anny_fit.procrustes_pose(params, swapped, np.ones(len(swapped))))
        return anny_fit.fit_correspondences(swapped, None, opts, init=start, deadline=deadline)
    out = dataclasses.replace(params, pose=params.pose.copy())
    if name == HEAD_MIRROR:  # a midline bone's mirror image: the same nod, the opposite turn and tilt
        labels = body.bone_labels()
        out.pose[[labels.index(b) for b in HEAD_BONES], 1:] *= -1.0
        return out
    out.pose[descendants(RESET_TOP[name])] = 0.0
    return out


def reach_move(params, name: str, points: np.ndarray, opts, deadline):
    """The limb of ``name`` (``REACH_CHAIN``: its top and end bones) pointed straight from its top joint at the
    mean of the scan's points (N, 3) that the body leaves unexplained (farther than ``SCAN_REACH`` from
    every body vertex) within the limb's reach (its length and ``REACH_MARGIN``): the limb started at rest,
    its bones from the top to the end placed on that line at their rest distances, those below the end (a
    hand's, a foot's) carried with it, then the body fitted to that skeleton (:func:`meshreg.anny_fit.fit_joints`).
    None when fewer than ``REACH_MIN_SHARE`` of the points are unexplained within reach. A limb fitted far
    from its points is held there by the scan points it lies on; pointed at the points nobody explains, a
    refinement can lay it on them."""
    from meshreg import anny_fit
    from meshreg.anny_data import anny_data

    labels, parents = list(anny_data().bone_labels), anny_data().bone_parents
    top, end = (labels.index(b) for b in REACH_CHAIN[name])
    chain = _chain(parents, top, end)  # the bones from the end up to the top
    start = dataclasses.replace(params, pose=params.pose.copy())
    start.pose[descendants(labels[top])] = 0.0
    rest = start.joints(canonical=True)  # the limb straight, at rest, on the fitted body
    length = np.linalg.norm(rest[end] - rest[top])
    unexplained = points[unexplained_mask(params.vertices(canonical=True), points)]
    unexplained = unexplained[np.linalg.norm(unexplained - rest[top], axis=1) < length + REACH_MARGIN]
    if len(unexplained) < REACH_MIN_SHARE * len(points):
        return None
    way = unexplained.mean(axis=0) - rest[top]
    way /= max(np.linalg.norm(way), 1e-9)
    target = rest.copy()
    for b in chain:
        target[b] = rest[top] + way * np.linalg.norm(rest[b] - rest[top])
    below = descendants(labels[end])[1:]
    target[below] = rest[below] - rest[end] + target[end]
    return anny_fit.fit_joints(start, target, opts, deadline=deadline)


def _chain(parents, top: int, end: int) -> list:
    """Bone indices from ``end`` up to ``top`` (both included) in Anny's tree."""
    chain = [end]
    while chain[-1] != top:
        chain.append(int(parents[chain[-1]]))
    return chain


def exchange_move(params, name: str, opts, deadline):
    """The arm of ``name`` (``EXCHANGE_CHAIN``: its shoulder, elbow and wrist bones) with its elbow and hand exchanged: started
    at rest, the upper arm pointed from the shoulder at the fitted wrist and the forearm from there back at the fitted elbow
    (each bone at its rest distance along its line, the hand carried with the wrist), then the body fitted to that skeleton
    (:func:`meshreg.anny_fit.fit_joints`) and the hand put at rest on the new forearm. Carried over as the fit had it, a hand
    folded at the wrist stayed folded, and the quick ranking, on a subset of the vertices, barely sees a hand: held-out hands
    on hips 11063, the exchange quick-ranked first in every pass and was never kept, the right hand 251 mm off, 35.56 mm V2V;
    with the hand at rest 1.42 (the hand's targets turned with the forearm instead: 1.46, but 3.35 -> 8.22 on 10108, its
    hand's roll lost; BENCHMARKS "Session 47"). Where the fit laid a bent arm as its mirror "V" (the elbow where the truth's hand
    is and the hand where its elbow is), the two shapes cover nearly the same points and no refinement crosses between
    them. None where the fitted arm is bent less than ``EXCHANGE_MIN_BEND_DEG`` (the fitted mirror V of held-out hands on
    hips 10001 bent 113 degrees; a wide pose's repair, 27.3 s, took 34.7 with the move tried on every arm)."""
    from meshreg import anny_fit
    from meshreg.anny_data import anny_data

    labels, parents = list(anny_data().bone_labels), anny_data().bone_parents
    top, mid, end = (labels.index(b) for b in EXCHANGE_CHAIN[name])
    fitted = params.joints(canonical=True)
    upper, fore = fitted[mid] - fitted[top], fitted[end] - fitted[mid]
    cos = upper @ fore / max(np.linalg.norm(upper) * np.linalg.norm(fore), 1e-12)
    if np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) < EXCHANGE_MIN_BEND_DEG:
        return None
    start = dataclasses.replace(params, pose=params.pose.copy())
    start.pose[descendants(labels[top])] = 0.0
    rest = start.joints(canonical=True)
    target = rest.copy()
    for a, b, aim in ((top, mid, fitted[end]), (mid, end, fitted[mid])):  # the upper arm, then the forearm
        origin = target[a]
        way = aim - origin
        way /= max(np.linalg.norm(way), 1e-9)
        for j in _chain(parents, a, b)[:-1]:  # a's bones down to b, b included
            target[j] = origin + way * np.linalg.norm(rest[j] - rest[a])
    below = descendants(labels[end])[1:]
    target[below] = rest[below] - rest[end] + target[end]
    out = anny_fit.fit_joints(start, target, opts, deadline=deadline)
    out.pose[descendants(labels[end])] = 0.0  # the hand at rest on the new forearm
    return out


def mirrored_arm_move(params, name: str, opts, deadline):
    """The arm of ``name`` (``MIRRORED_TOP``: its top bone, the hand below it included) fitted where the other arm is, mirrored
    across the body's midplane (through the midpoints of the fitted shoulders and hips, ``SAGITTAL_PAIRS``, normal to the
    left-right line between them): started at rest, the body fitted to that skeleton (:func:`meshreg.anny_fit.fit_joints`).
    A single view sees one arm well and the far one hardly; many stances hold the arms alike."""
    from meshreg import anny_fit, body
    from meshreg.anny_data import anny_data

    labels = list(anny_data().bone_labels)
    arm = descendants(MIRRORED_TOP[name])
    joints = params.joints(canonical=True)
    left, right = (joints[[labels.index(pair[k]) for pair in SAGITTAL_PAIRS]] for k in (0, 1))
    normal = (left - right).sum(axis=0)
    normal /= max(np.linalg.norm(normal), 1e-9)
    centre = 0.5 * (left + right).mean(axis=0)
    other = joints[body.mirror_bones()[arm]]
    target = joints.copy()
    target[arm] = other - 2.0 * ((other - centre) @ normal)[:, None] * normal
    start = dataclasses.replace(params, pose=params.pose.copy())
    start.pose[arm] = 0.0
    return anny_fit.fit_joints(start, target, opts, deadline=deadline)


RESET_MIN_DEG = 60.0  # the swap check's resets without a kept swap: only of a limb whose top bone is turned at least this far


def folded_resets(params) -> tuple:
    """The moves of ``RESETS`` whose top bone (``RESET_TOP``: the knee, elbow or shoulder) ``params`` turns at
    least ``RESET_MIN_DEG`` from rest."""
    from meshreg import body

    labels = body.bone_labels()
    turn = lambda name: np.degrees(np.linalg.norm(params.pose[labels.index(RESET_TOP[name])]))
    return tuple(m for m in RESETS if turn(m) >= RESET_MIN_DEG)


def refined_on_scan(params, target, opts, deadline, stop=None):
    """``params`` refined on the scan's surface from where it stands (:func:`meshreg.anny_fit.refine_to_scan`, no
    correspondences): the repair's refinement of a moved body."""
    from meshreg import anny_fit

    return anny_fit.refine_to_scan(params, target.points, None, None, opts, deadline, target.normals, stop=stop,
                                   border=target.border, outward=target.outward, camera=target.camera)


def rest_gain(params, name: str) -> float:
    """How far a reset move (``RESET_TOP``) takes ``params`` toward rest: the sum of the squared rotations (rad^2)
    of the bones it puts at rest; 0 for any other move."""
    if name not in RESET_TOP:
        return 0.0
    return float(np.square(params.pose[descendants(RESET_TOP[name])]).sum())


def repair_limbs(params, score: float, target, opts, deadline, stages=None, passes: int = REPAIR_PASSES, judge=None,
                 slack: float = 1.0, min_gain: float = 0.0, tie: float = 0.0, any_start: tuple = ()):
    """Repair of a refined body that explains the scan poorly: in each stage every move
    (:func:`limb_move`) is refined on the scan quickly (``REPAIR_ROUNDS`` rounds on ``REPAIR_VERTICES``
    vertices) and the best-explaining one, if better than the body (``slack``), is refined fully and
    kept if it is still better (``min_gain``). A move scoring above ``HOPELESS_RATIO`` times the body's score after
    ``HOPELESS_ROUNDS`` quick round is dropped there (measured on the 47 full scans of ``case_set.py
    --set full|booth|sparse``: after one round the stage winners scored at most 1.52 times it, and
    149 of 602 losers above 2; 18% of the quick rounds saved, every choice the same), and one scoring above
    ``START_HOPELESS`` times it as built is not refined at all (measured on the 39 full scans of ``--set full|poses``:
    the moves refined fully scored at most 1.73 times it as built; of the 127 of 474 above 2.5, 125 were dropped after
    their first round, the other 2 quick-scored 1.37 times it or more; BENCHMARKS "Session 34"). A stage that
    already ran on the same body and kept nothing is skipped (its moves are deterministic, so it
    would keep nothing again). The stages run again while a pass keeps a move (``REPAIR_PASSES`` at most: a
    forearm reset twice measured 42.6 -> 13.5 mm where once gave 42.6; ``FLIP`` runs in the first
    pass only; its own stage, since on a dev scan a leg swap that ranked better led to 323 mm where
    the flip led to 67.8). ``stages``: tuples of move names, default ``STAGES``; ``passes``: at most
    this many; ``judge``: vertices (V, 3) -> score, default ``fit_score`` on the target; ``slack``: in the
    first pass the best move is refined fully when its quick score is below ``slack`` times the body's
    (in later passes when below it); ``min_gain``: it is kept when its full score is below
    ``1 - min_gain`` times the body's; ``tie`` (single views: ``SINGLE_VIEW_TIE``): where reset moves (``RESET_TOP``)
    quick-score below ``1 + tie`` times the best of the body's score and the moves', the one taking the body farthest
    toward rest (:func:`rest_gain`) is
    refined fully instead and kept if it scores below ``1 + tie`` times the body's (a limb the scan cannot see is
    likelier at rest than where the fit left it); ``any_start``: moves refined quickly however they score as built
    (``START_HOPELESS`` does not drop them). Returns (params, its score, names of the moves kept)."""
    from meshreg.api import fit_score

    judge = judge or (lambda v: fit_score(v, target.points))
    quick = dataclasses.replace(opts, scan_rounds=REPAIR_ROUNDS, vertex_subset=REPAIR_VERTICES, **QUICK_REFINEMENT)
    hopeless = lambda r, moved: r + 1 == HOPELESS_ROUNDS and judge(moved.vertices(canonical=True)) > HOPELESS_RATIO * score
    kept, idle = [], {}  # idle: stage -> len(kept) when it last ran and kept nothing
    for k in range(passes):
        before = len(kept)
        for i, stage in enumerate(stages or STAGES):
            if idle.get(i) == len(kept):  # it ran on this very body and kept nothing: it would again
                continue
            best = None
            names = [name for name in stage if not (k and name in (FLIP, UPPER_FLIP))]  # flipping back later would undo it

            def ranked(name, params=params):
                """(quick score, the moved body quick-refined, name), or None: the move does not apply to this body, or
                is hopeless as built or after its first quick round."""
                deadline.check("the limb repair")
                moved = limb_move(params, name, quick, deadline, target.points)
                if moved is None or (name not in any_start and judge(moved.vertices(canonical=True)) > START_HOPELESS * score):
                    return None
                moved = refined_on_scan(moved, target, quick, deadline, stop=hopeless)
                if len(moved.info["scan_refinement"]) < quick.scan_rounds:  # dropped as hopeless
                    return None
                return judge(moved.vertices(canonical=True)), moved, name

            tries = [t for t in parallel.map_tasks(ranked, names) if t is not None]  # independent: both cores (meshreg.parallel)
            for tried in tries:
                if best is None or tried[0] < best[0]:
                    best = tried
            refine_below, keep_below = (slack if k == 0 else 1.0) * score, (1.0 - min_gain) * score
            if tie > 0:  # resets explaining the scan about as well as the best: the one taking the body farthest toward rest
                band = (1.0 + tie) * min(score, best[0] if best is not None else score)
                near = [t for t in tries if t[0] < band and rest_gain(params, t[2]) > 0]
                if near:
                    best = max(near, key=lambda t: rest_gain(params, t[2]))
                    refine_below = keep_below = (1.0 + tie) * score
            if best is not None and best[0] < refine_below:  # (nearly) better refined quickly: refine it fully
                full = refined_on_scan(best[1], target, opts, deadline)
                s = judge(full.vertices(canonical=True))
                if s < keep_below:
                    params, score = full, s
                    kept.append(best[2])
                    continue
            idle[i] = len(kept)
        if len(kept) == before:
            break
    return params, score, kept


def check_swaps(params, score: float, target, opts, deadline, judge, head: bool):
    """The repair of a full scan's body under ``REPAIR_SCORE``: the swaps (``SWAPS``; with ``head``, i.e. above
    ``HEAD_REPAIR_SCORE``, the best refined fully when quick-ranked within ``REPAIR_SLACK`` of the body and kept
    by ``REPAIR_MIN_GAIN``, as in the repair: BENCHMARKS "Session 28") and, with ``head``, the head stage, one
    pass; where a swap is kept, the resets next (``RESETS``: uncrossed, a knee is often bent the wrong way; measured on held-out wide 5020, its body at 14.99 mm just under the
    threshold: 20.9 -> 1.6 mm V2V, BENCHMARKS "Session 18"), and the resets on the body before the swap
    as well, the better-scoring of the two kept ("Session 25"); with ``head`` and no swap kept, the resets
    of the limbs turned at least ``RESET_MIN_DEG`` (:func:`folded_resets`; kept by ``REPAIR_MIN_GAIN``;
    "Session 25"); then the facing flipped (``FLIP``, refined
    fully when quick-ranked within ``REPAIR_SLACK`` of the body and kept by ``REPAIR_MIN_GAIN``, as in
    the repair: a body fitted front-to-back can explain a scan as well as 14.2 mm, against 10.6 flipped;
    measured on a cut scan, 198.8 -> 52.1 mm V2V, BENCHMARKS "Session 24"); then, where the body still leaves more than
    ``UNEXPLAINED_REPAIR_SHARE`` of the scan's points unexplained (:func:`unexplained_mask`), the repair's limb stages
    (``LOCAL_STAGES``, ``LOCAL_PASSES`` passes, refined fully within ``REPAIR_SLACK``, kept by ``REPAIR_MIN_GAIN``: held-out arms crossed
    10100, 28.18 -> 2.58 mm, "Session 41"). Returns (params, score, moves kept)."""
    before = (params, score)
    # a body explaining the scan poorly (above HEAD_REPAIR_SCORE): a swap quick-ranked within REPAIR_SLACK is refined fully
    # and kept by REPAIR_MIN_GAIN, as in the repair (held-out 5020: swapped legs quick-scored 14.82 against the body's 14.64,
    # refined 10.1 -> 1.4 mm V2V with a reset; not refined, 47.6)
    params, score, kept = repair_limbs(params, score, target, opts, deadline, (SWAPS,), 1, judge,
                                       slack=REPAIR_SLACK if head else 1.0, min_gain=REPAIR_MIN_GAIN if head else 0.0)
    if head:
        params, score, more = repair_limbs(params, score, target, opts, deadline, (HEAD_STAGE,), 1, judge)
        kept = kept + more
    if any(m in SWAPS for m in kept):
        params, score, more = repair_limbs(params, score, target, opts, deadline, (RESETS,), 1, judge)
        # the resets on the body before the swap too: a knee bent the wrong way can let the swapped legs
        # explain the scan better than the body, yet worse than the body with that knee reset (meshes 7300:
        # 14.0 mm; swapped 7.2 mm, 83 mm V2V; reset instead 4.3 mm, 1.0 mm V2V; BENCHMARKS "Session 25")
        alt, alt_score, alt_kept = repair_limbs(*before, target, opts, deadline, (RESETS,), 1, judge)
        if alt_kept and alt_score < score:
            params, score, kept, more = alt, alt_score, [], alt_kept
        kept = kept + more
    elif head and (folded := folded_resets(params)):  # explaining the scan this poorly (above HEAD_REPAIR_SCORE), a knee or
        # elbow folded far may be folded the wrong way (meshes 7300 dense: 12.8 mm, 51.2 mm V2V; the left lower
        # leg at rest 3.4 mm, 1.1 mm V2V); a limb near rest is not tried (its reset ends where the body is)
        params, score, more = repair_limbs(params, score, target, opts, deadline, (folded,), 1, judge,
                                           min_gain=REPAIR_MIN_GAIN)
        kept = kept + more
    # last, on the body the swaps left: tried first, a flip beat a body with crossed legs and a bent knee
    # (a test's 48 mm; flipped, then swapped, it ended facing backwards, legs 833 mm off)
    params, score, more = repair_limbs(params, score, target, opts, deadline, ((FLIP,),), 1, judge, slack=REPAIR_SLACK,
                                       min_gain=REPAIR_MIN_GAIN)
    kept = kept + more
    # a forearm fitted onto another part (held-out arms crossed 10100: the right hand on the face, 184 mm off, the body
    # scoring 8.8 mm) leaves its own points unexplained, which the score, a mean, barely sees
    if unexplained_mask(params.vertices(canonical=True), target.points).mean() > UNEXPLAINED_REPAIR_SHARE:
        params, score, more = repair_limbs(params, score, target, opts, deadline, LOCAL_STAGES, LOCAL_PASSES, judge, slack=REPAIR_SLACK,
                                           min_gain=REPAIR_MIN_GAIN)
        kept = kept + more
    return params, score, kept


def hands_rested(params, score: float, target, opts, deadline, judge, kept):
    """After the repair: the hand of each arm whose elbow and hand were exchanged (``EXCHANGES`` in ``kept``) put at rest
    (``EXCHANGE_HAND``) and the body refined fully, kept if it explains the scan better by ``REPAIR_MIN_GAIN``. The
    exchange rebuilds the arm from where its elbow and hand were and leaves the wrist as it comes; the quick ranking of
    the repair, on a subset of the vertices, barely sees a hand (held-out hands on hips 11026: both arms exchanged, the
    left hand bent onto the hip, 80 mm off, 18.85 mm V2V; both hands at rest, 12.17). Returns (params, score, moves kept)."""
    more = []
    for exchange, hand in EXCHANGE_HAND.items():
        if exchange not in kept:
            continue
        deadline.check("the hands at rest")
        moved = limb_move(params, hand, opts, deadline, target.points)
        if moved is not None:
            params, score, better = refined_if_better(moved, params, score, target, opts, deadline, judge)
            more = more + [hand] if better else more
    return params, score, more


def phenotype_restarted(params, score: float, target, opts, deadline, judge):
    """The body refined again (fully) from the mean phenotype, its pose kept; kept if it explains the scan better by
    ``REPAIR_MIN_GAIN``. Returns (params, score, kept). A fit from LVD's start can end its phenotype in a local minimum
    (a child fitted as a short old adult at age 0.87, height 0 and weight 0, against the truth's 0.14, 0.81 and 0.30)."""
    start = dataclasses.replace(params, phenotype=np.full_like(params.phenotype, 0.5), pose=params.pose.copy())
    return refined_if_better(start, params, score, target, opts, deadline, judge)


def refined_if_better(start, params, score: float, target, opts, deadline, judge):
    """``start`` refined fully on the scan, in place of the body ``params`` (scoring ``score``) if ``judge`` scores it
    better by ``REPAIR_MIN_GAIN``. Returns (params, score, whether ``start`` was kept)."""
    full = refined_on_scan(start, target, opts, deadline)
    s = judge(full.vertices(canonical=True))
    if s < (1.0 - REPAIR_MIN_GAIN) * score:
        return full, s, True
    return params, score, False


def limits_freed(params, score: float, target, opts, deadline, judge):
    """The repaired body refined ``FREED_ROUNDS`` more rounds in wider joint limits
    (``FitOptions.freed_limits``: the elbows free to bend about their own hinge too, the shoulders, spine and hips in
    wider boxes), the matching not annealed; kept if ``judge`` scores it lower than ``score``. Returns (params, score);
    ``params.info["freed_limits"]`` says which."""
    polished = refined_on_scan(params, target, dataclasses.replace(opts, freed_limits=True, scan_rounds=FREED_ROUNDS,
                                                                   scan_sigma_start=0.0, scan_reach_start=0.0), deadline)
    s = judge(polished.vertices(canonical=True))
    kept = s < score
    out, best = (polished, s) if kept else (params, score)
    said = {"score_before": round(score, 5), "score_after": round(s, 5), "kept": bool(kept)}
    return dataclasses.replace(out, info={**out.info, "freed_limits": said}), best  # the caller's body untouched


def unexplained_mask(vertices: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N,) bool: the scan's points (N, 3) farther than ``anny_fit.SCAN_REACH`` from every body vertex (V, 3), both
    canonical metres. Their share is a limb's worth where a limb lies on another part, and about 0 where the body is
    right (measured on the 146 full scans of the case sets, combo sets and cut scans under ``REPAIR_SCORE``, after the
    swap check: at most 0.024%, on a scan with a floor and stray points; 0.54% on held-out arms crossed 10100, its right
    hand on the face; BENCHMARKS "Session 41")."""
    from scipy.spatial import cKDTree

    from meshreg.anny_fit import SCAN_REACH

    return cKDTree(vertices).query(points)[0] > SCAN_REACH


def moves_refined_fully(params, score: float, target, opts, deadline, judge):
    """The second opinion's last try on a suspect full scan: the facing flipped and each swap (``FLIP``, ``SWAPS``)
    refined fully, not ranked by a quick refinement first (measured on held-out wide 6022, its repaired body scoring
    17.1 mm, 184 mm V2V: swapped legs quick-scored 19.1, refined fully 10.7 mm, 2.1 mm V2V; on dev wide 6020 the flip
    24.4 -> 12.4 mm, 292 -> 47 mm V2V; BENCHMARKS "Session 30"); the best kept if it explains the scan better by
    ``REPAIR_MIN_GAIN``, then the resets (``RESETS``, one pass, as after a kept swap in :func:`check_swaps`) and the
    limbs pointed at the unexplained points (``REACHES``: unseen wide 8203, session 31's repaired body with its flip
    refined fully and a knee reset scoring 32.5 mm, 172 mm V2V, its left arm fitted far from its points; the left arm pointed at them 14.4 mm,
    2.4 mm V2V; BENCHMARKS "Session 32"). Returns (params, score, moves kept; empty when none)."""
    def refined(name):
        deadline.check("the fully refined moves")
        full = refined_on_scan(limb_move(params, name, opts, deadline), target, opts, deadline)
        return judge(full.vertices(canonical=True)), full, name

    best = None
    for tried in parallel.map_tasks(refined, (FLIP,) + SWAPS):  # independent: both cores (meshreg.parallel)
        if best is None or tried[0] < best[0]:
            best = tried
    if best[0] >= (1.0 - REPAIR_MIN_GAIN) * score:
        return params, score, []
    params, score, more = repair_limbs(best[1], best[0], target, opts, deadline, (RESETS, REACHES), 1, judge)
    return params, score, [best[2] + " (refined fully)"] + more


def start_score(model, points: np.ndarray, tmpl) -> float:
    """How well LVD's first view, explained by Anny (steps 1-2), fits points (N, 3): ``fit_score``
    (m). Used to test a scan's up axis (:func:`meshreg.api.register`, ``up="auto"``)."""
    from meshreg import anny_fit
    from meshreg.api import fit_score

    v, conf, _ = lvd_view(model, points, tmpl, 0.0)
    params = anny_fit.fit_correspondences(v, conf, anny_fit.FitOptions(iters=FIT_ITERS))
    return fit_score(params.vertices(canonical=True), points)


def max_limb_deg(params) -> float:
    """The largest rotation (degrees) of a fitted body's limb joints (the bones with joint limits)."""
    from meshreg import anny_fit

    return float(np.degrees(np.linalg.norm(params.pose[anny_fit.bone_groups()["limbs"]], axis=1)).max())


def run(tmpl, target, model, opts, lm, seed, progress, deadline, timings):
    """The hybrid on a prepared target (canonical frame). Returns the dict of ``api._nicp_pipeline``
    (template, result, history, align, landmarks) plus ``lvd`` info. A suspect full-scan result gets
    a second opinion (step 7 of the module's description)."""
    from meshreg.api import fit_quality, fit_score

    cache = {}  # LVD's predictions and their explained bodies, shared by the second opinion
    fit = _run(tmpl, target, model, opts, lm, seed, progress, deadline, timings, cache, keep=True)
    info = fit["align"]
    if info["scores_are"] != "fit_score" or not fit_quality(fit["result"][0], target.points, "anny")["suspect"]:
        return fit
    share = fit_quality(fit["result"][0], target.points, "anny", unexplained=target.main_points)["unexplained_share"]
    if share > NOT_A_BODY_SHARE:
        info["second_opinion"] = {"skipped": "not_a_body", "unexplained_share": share}
        if progress:
            print(f"hybrid: {100 * share:.0f}% of the scan's points lie far from the best body found: it does not look like one"
                  " body; no second opinion", file=sys.stderr, flush=True)
        return fit
    if progress:
        print("hybrid: the fit is suspect: refining again with L-BFGS started afresh every round, and its flip and swaps fully ...",
              file=sys.stderr, flush=True)
    t, other_timings = time.perf_counter(), {}
    other = _run(tmpl, target, model, opts, lm, seed, progress, deadline, other_timings, cache, keep=False)
    swapped = _run(tmpl, target, model, opts, lm, seed, progress, deadline, other_timings, cache, keep=True, full_moves=True)
    timings["second_opinion"] = time.perf_counter() - t
    # a flip or swap moves whole limbs' correspondences: kept only where the result is no longer suspect (measured on sparse
    # 7110: its legs swapped scored 12.9 mm against 19.8 after NICP, 111.5 mm V2V against 22.0, its body still suspect)
    rejected = swapped is not None and fit_quality(swapped["result"][0], target.points, "anny", swapped["align"]["anny_body_score"])["suspect"]
    if rejected:
        swapped = None
    names = ("kept_curvature", "afresh", "full_moves")
    fits = [fit, other, swapped]
    scores = [fit_score(f["result"][0], target.points) if f is not None else float("inf") for f in fits]
    chosen = int(np.argmin(scores))
    second = {"kept_curvature_score": round(scores[0], 5), "afresh_score": round(scores[1], 5),
              "full_moves_score": round(scores[2], 5) if swapped is not None else None,
              "chosen": names[chosen], "afresh_limb_repairs": other["align"].get("limb_repairs"),
              "full_moves_limb_repairs": swapped["align"].get("limb_repairs") if swapped is not None else None,
              "full_moves_rejected": bool(rejected)}
    fit = fits[chosen]
    fit["align"]["second_opinion"] = second
    return fit


def _run(tmpl, target, model, opts, lm, seed, progress, deadline, timings, cache, keep, full_moves=False):
    """Steps 1-6 of the module's description; ``cache``: of LVD's views (degrees ->
    prediction, explained body, and the repaired body of each ``keep``) that a second run reuses; ``keep``:
    ``scan_keep_curvature`` on full scans; ``full_moves``: the repaired body is tried with the moves of
    :func:`moves_refined_fully` (None when none is kept)."""
    from meshreg import anny_fit, body
    from meshreg.api import _nicp_pipeline, camera_report, fit_score, relative_score, run_nicp, view_score

    sided = one_sidedness(target.normals)
    partial = sided > PARTIAL_SIDEDNESS or target.eye is not None  # a depth camera's view, its eye given
    # bodies are compared by what explains the scan; on a single view only by the part its camera sees
    # (measured on 18 dev views: mean 31.9 -> 27.8 mm); the thresholds below stay on fit_score's scale
    if partial:
        faces = body.faces()
        judge = lambda v: view_score(v, faces, target.points, target.camera)
    else:
        judge = lambda v: fit_score(v, target.points)
    rough = {}  # fit_score of each view's fit and of the refined body ("body"), for the thresholds
    # on a single-view scan the refinement matches only points whose normals agree (no front-to-back matches)
    refinement = SINGLE_VIEW_REFINEMENT if partial else {**FULL_SCAN_REFINEMENT, "scan_keep_curvature": keep}
    fo = anny_fit.FitOptions(iters=FIT_ITERS, scan_normal_match=partial, **refinement)
    fits = {}  # by view (degrees): [score, params, vertices, confidence, refined]
    predictions = cache.setdefault("lvd", {})  # by view: LVD's output
    explained = cache.setdefault("anny", {})  # by view: (score, params, rough score) of its explained body

    def explain(prediction):
        """LVD's prediction explained by Anny: (score, params, rough score)."""
        params = anny_fit.fit_correspondences(prediction[0], prediction[1], fo, deadline=deadline)
        b = params.vertices(canonical=True)
        score = judge(b)
        return score, params, score if not partial else fit_score(b, target.points)

    def lvd_and_fit(degs, points):
        """LVD's views ``degs`` of ``points`` (here, in turn) and their bodies explained by Anny (on both cores:
        :mod:`meshreg.parallel`): [(prediction, (score, params, rough score))] in the order of ``degs``."""
        t = time.perf_counter()
        preds = [lvd_view(model, points, tmpl, deg) for deg in degs]
        timings["lvd"] = timings.get("lvd", 0.0) + time.perf_counter() - t
        deadline.check("LVD")
        t = time.perf_counter()
        bodies = parallel.map_tasks(explain, preds) if len(preds) > 1 else [explain(p) for p in preds]
        timings["anny_fit"] = timings.get("anny_fit", 0.0) + time.perf_counter() - t
        return list(zip(preds, bodies))

    inputs = target.lvd_inputs()
    if "lvd_points" not in cache:  # step 1: where clusters are kept apart, all points or the main surface alone
        cache["lvd_points"] = "all"
        if len(inputs) > 1:
            both = {name: lvd_and_fit([0.0], pts)[0] for name, pts in inputs.items()}
            cache["lvd_points"] = min(both, key=lambda name: both[name][1][0])
            predictions[0.0], explained[0.0] = both[cache["lvd_points"]]
    lvd_points = inputs[cache["lvd_points"]]

    def try_views(views, ahead=()):
        """The LVD views ``views`` among the fits; ``ahead``: views likely asked for next, predicted and explained now
        beside them (the second core is idle otherwise) but not among the fits yet."""
        missing = [deg for deg in (*views, *ahead) if deg not in predictions]
        for deg, (prediction, fitted) in zip(missing, lvd_and_fit(missing, lvd_points) if missing else ()):
            predictions[deg], explained[deg] = prediction, fitted
        for deg in views:
            if deg in fits:
                continue
            v, conf, _ = predictions[deg]
            score, params, rough[deg] = explained[deg]
            fits[deg] = [score, params, v, conf, None]

    def refine_best():
        best = min(fits, key=lambda k: fits[k][0])
        if fits[best][4] is None:  # refine the best on the scan's surface
            t = time.perf_counter()
            _, params, v, conf, _ = fits[best]
            params = anny_fit.refine_to_scan(params, target.points, v, conf, fo, deadline, target.normals, border=target.border,
                                             outward=target.outward, camera=target.camera)
            body_v = params.vertices(canonical=True)
            fits[best][4] = (judge(body_v), params, body_v)
            rough["body"] = fits[best][4][0] if not partial else fit_score(body_v, target.points)
            timings["anny_refine"] = timings.get("anny_refine", 0.0) + time.perf_counter() - t
        return fits[best][4]

    state = cache.get(("body", keep))  # the repaired body of an earlier run with the same refinement
    if state is None:
        # a single view's whole-body fit_score is above GOOD_FIT on nearly all (83 of 88 in session 51's sets): its turned view
        # is explained beside the first; on a full scan not (asked on 18 of 24 wide and held-out scans, the demo's not: its
        # LVD views took 2.79 -> 4.17 s where the turned one went unused, 6.31 -> 4.33 where it was used; BENCHMARKS "Session 53")
        try_views(VIEWS[0], VIEWS[1] if partial else ())
        if min(rough.values()) > GOOD_FIT:  # LVD may have confused front and back
            try_views(VIEWS[1])
        body_score, params, body_v = refine_best()
        if rough["body"] > FALLBACK_SCORE:  # LVD's start looks wrong: ask it from two more directions
            try_views(VIEWS[2])
            body_score, params, body_v = refine_best()
        # full scans: crossed or bent-back limbs? (the swaps are tried on every full scan: refined this
        # far, crossed legs explain the scan almost as well as the truth.) Single views (whose score
        # cannot judge limbs): the fitted head often turns with LVD's errors on a view from behind, so it is
        # retried at rest
        t = time.perf_counter()
        limbs = not partial and body_score > REPAIR_SCORE
        head = partial or body_score > HEAD_REPAIR_SCORE
        if progress and limbs:
            print(f"hybrid: the fitted body explains the scan poorly (fit score {body_score * 1000:.1f} mm): "
                  "repairing its limbs (up to ~1 min) ...", file=sys.stderr, flush=True)
        if limbs:
            params, body_score, repairs = repair_limbs(params, body_score, target, fo, deadline, judge=judge, slack=REPAIR_SLACK,
                                                       min_gain=REPAIR_MIN_GAIN)
        elif partial:
            params, body_score, repairs = repair_limbs(params, body_score, target, fo, deadline, SINGLE_VIEW_STAGES, 1, judge,
                                                       tie=SINGLE_VIEW_TIE, any_start=SINGLE_VIEW_ANY_START)
            params, body_score, more = repair_limbs(params, body_score, target, fo, deadline, (MIRRORED_ARMS,), 1, judge,
                                                    min_gain=REPAIR_MIN_GAIN)
            repairs = repairs + more
        else:
            params, body_score, repairs = check_swaps(params, body_score, target, fo, deadline, judge, head)
        timings["limb_repair" if limbs else "head_repair" if head else "swap_check"] = time.perf_counter() - t
        if not partial and relative_score(params.vertices(canonical=True), body_score, target.points) > PHENOTYPE_RESTART_RELATIVE:
            t = time.perf_counter()
            params, body_score, restarted = phenotype_restarted(params, body_score, target, fo, deadline, judge)
            repairs = repairs + (["phenotype restarted from the mean"] if restarted else [])
            timings["phenotype_restart"] = time.perf_counter() - t
        if not partial and any(m in EXCHANGE_HAND for m in repairs):
            t = time.perf_counter()
            params, body_score, rested = hands_rested(params, body_score, target, fo, deadline, judge, repairs)
            repairs = repairs + rested
            timings["hands_rested"] = time.perf_counter() - t
        if FREED_ROUNDS:
            t = time.perf_counter()
            params, body_score = limits_freed(params, body_score, target, fo, deadline, judge)
            timings["freed_limits"] = time.perf_counter() - t
        cache[("body", keep)] = state = (params, body_score, repairs, dict(fits), dict(rough))
    params, body_score, repairs, fits, rough = state
    if full_moves:  # the second opinion's last try: the flip and each swap refined fully (their quick ranking can hide one)
        t = time.perf_counter()
        params, body_score, more = moves_refined_fully(params, body_score, target, fo, deadline, judge)
        timings["full_moves"] = time.perf_counter() - t
        if not more:
            return None
        repairs = repairs + more
    body_v = params.vertices(canonical=True)
    t = time.perf_counter()
    start = tmpl.with_vertices(body_v)
    short = dataclasses.replace(opts, stiffness=tuple(opts.stiffness[SKIP_LEVELS:]) or opts.stiffness)
    ident = Similarity(1.0, np.eye(3), np.zeros(3))
    verts, c, match, history = run_nicp(start, target, ident, short, lm, progress, deadline)
    timings["nicp"] = time.perf_counter() - t
    name = lambda k: f"{k:g}deg"
    info = {"lvd_view": name(min(fits, key=lambda k: fits[k][0])), "lvd": predictions[0.0][2],
            "anny_fit_scores": {name(k): round(f[0], 5) for k, f in fits.items()},
            "anny_body_score": round(body_score, 5), "anny_phenotype": params.phenotype.round(4).tolist(),
            "limb_repairs": repairs, "scores_are": "view_score" if partial else "fit_score"}
    if "freed_limits" in params.info:
        info["freed_limits"] = params.info["freed_limits"]
    if target.apart is not None:
        info["lvd_points"] = cache["lvd_points"]
    result = {"template": start, "result": (verts, c, match), "history": history, "align": info, "landmarks": lm}
    score = judge(verts)
    info["hybrid_scores"] = {"anny": round(score, 5)}
    info["hybrid_choice"] = "anny"
    bent = max_limb_deg(params)
    info["anny_max_joint_deg"] = round(bent, 1)
    info["scan_one_sidedness"] = round(sided, 3)
    if partial:
        info["camera"] = camera_report(target)
    # NICP alone from the rest template: competitive near the rest pose (no limb twist to find)
    # and a last resort when the learned start looks wrong
    mild = bent < MILD_POSE_DEG and (partial or score > MILD_FALLBACK_SCORE)
    if (rough["body"] if partial else body_score) > FALLBACK_SCORE or mild:
        alone = _nicp_pipeline(tmpl, target, lm, opts, seed, progress, deadline, timings, "fallback_")
        s_alone = judge(alone["result"][0])
        info["hybrid_scores"]["nicp"] = round(s_alone, 5)
        if partial:  # fit_score cannot see the unseen side slide: NICP alone only where it barely moved
            wins = alone["align"]["nicp_mean_move_m"] < SINGLE_VIEW_MAX_MOVE and s_alone < SINGLE_VIEW_SCORE_SLACK * score
        else:
            wins = s_alone < score
        if wins:
            info["hybrid_choice"] = "nicp"
            alone["align"] = {**alone["align"], **info}
            return alone
    return result


HAND_SKIP_LEVELS = 0  # NICP stiffness levels skipped when starting from LVD's hand (0-2 measured within 0.7 mm)


def run_hand(tmpl, target, model, opts, lm, seed, progress, deadline, timings):
    """The hybrid for the ``anny-hand`` template (no parametric hand fit): LVD predicts the hand,
    NICP takes LVD's hand as its template and brings it onto the scan's surface; NICP alone from the
    rest hand runs too, and the better ``fit_score`` wins (NICP alone is the more exact on open
    hands, LVD's start on curled ones). Returns the dict of ``api._nicp_pipeline``.
    """
    from meshreg.api import _nicp_pipeline, fit_score, run_nicp
    from meshreg.methods.lvd.infer import predict_target

    t = time.perf_counter()
    v, conf, lvd_info = predict_target(model, target, tmpl)
    timings["lvd"] = time.perf_counter() - t
    deadline.check("LVD")
    t = time.perf_counter()
    begin = tmpl.with_vertices(v)
    short = dataclasses.replace(opts, stiffness=tuple(opts.stiffness[HAND_SKIP_LEVELS:]) or opts.stiffness)
    verts, c, match, history = run_nicp(begin, target, Similarity(1.0, np.eye(3), np.zeros(3)), short, lm, progress, deadline)
    timings["nicp"] = time.perf_counter() - t
    info = {"lvd": lvd_info, "hybrid_scores": {"lvd": round(fit_score(verts, target.points), 5)}, "hybrid_choice": "lvd"}
    alone = _nicp_pipeline(tmpl, target, lm, opts, seed, progress, deadline, timings, "fallback_")
    info["hybrid_scores"]["nicp"] = round(fit_score(alone["result"][0], target.points), 5)
    if info["hybrid_scores"]["nicp"] < info["hybrid_scores"]["lvd"]:
        info["hybrid_choice"] = "nicp"
        alone["align"] = {**alone["align"], **info}
        return alone
    return {"template": begin, "result": (verts, c, match), "history": history, "align": info, "landmarks": lm}
