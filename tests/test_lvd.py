"""LVD: network shapes and gradients, the distance grid, training, shipped weights, descent."""
import dataclasses
import json

import numpy as np
import pytest
import torch
from scipy.spatial.distance import cdist

from meshreg.methods.lvd.model import LVD, LvdConfig, distance_grid, sample_features

SMALL = LvdConfig(grid=16, channels=(4, 8), hidden=32, fourier=2, iters=4)


def _rest(rng, n=50):
    return rng.normal(size=(n, 3)) * [0.2, 0.1, 0.6]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_shapes_clip_and_finite_gradients(rng, dtype):
    m = LVD(_rest(rng), SMALL).to(dtype)
    grid = torch.rand(2, 3, 16, 16, 16, dtype=dtype)
    vols = m.encoder(grid)
    assert [tuple(v.shape) for v in vols] == [(2, 3, 16, 16, 16), (2, 4, 16, 16, 16), (2, 8, 8, 8, 8)]
    q = torch.rand(2, 7, 3, dtype=dtype) * 2 - 1
    q[0, 0] = torch.tensor([1.0, -1.0, 1.0])  # a corner of the grid
    vid = torch.randint(0, 50, (2, 7))
    out = m.step(vols, q.requires_grad_(True), vid)
    assert out.shape == (2, 7, 3) and out.dtype == dtype
    assert (out.norm(dim=-1) <= SMALL.clip + 1e-6).all()
    out.sum().backward()
    assert torch.isfinite(q.grad).all()
    assert all(torch.isfinite(p.grad).all() for p in m.parameters() if p.grad is not None)


def test_gradients_finite_on_degenerate_input(rng):
    """An empty-looking grid (all ones: nothing nearby) and a zero step still give finite gradients."""
    m = LVD(_rest(rng), SMALL)
    for p in m.head.net[-1].parameters():
        torch.nn.init.zeros_(p)  # the head outputs exactly 0: the clip's norm is 0
    vols = m.encoder(torch.ones(1, 3, 16, 16, 16))
    out = m.step(vols, torch.zeros(1, 3, 3), torch.zeros(1, 3, dtype=torch.long))
    out.sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in m.parameters() if p.grad is not None)


def test_trilinear_features_match_a_slow_reference(rng):
    vol = torch.rand(1, 2, 4, 5, 6, dtype=torch.float64)  # (C, D=z, H=y, W=x)
    q = torch.rand(1, 9, 3, dtype=torch.float64) * 1.6 - 0.8
    got = sample_features([vol], q)[0]
    for k, (x, y, z) in enumerate(q[0].tolist()):
        # align_corners=False: index = ((coord + 1) * size - 1) / 2
        ix, iy, iz = ((x + 1) * 6 - 1) / 2, ((y + 1) * 5 - 1) / 2, ((z + 1) * 4 - 1) / 2
        ref = 0
        for cz in (0, 1):
            for cy in (0, 1):
                for cx in (0, 1):
                    jz, jy, jx = int(np.floor(iz)) + cz, int(np.floor(iy)) + cy, int(np.floor(ix)) + cx
                    w = (1 - abs(iz - jz)) * (1 - abs(iy - jy)) * (1 - abs(ix - jx))
                    jz, jy, jx = min(max(jz, 0), 3), min(max(jy, 0), 4), min(max(jx, 0), 5)
                    ref = ref + w * vol[0, :, jz, jy, jx]
        np.testing.assert_allclose(got[k].numpy(), ref.numpy(), atol=1e-12)


def test_distance_grid_matches_brute_force(rng):
    cfg = LvdConfig(grid=8)
    pts = rng.uniform(-0.5, 0.5, (200, 3))
    g = distance_grid(pts, cfg)
    c = (np.arange(8) + 0.5) / 8 * 2 - 1
    zz, yy, xx = np.meshgrid(c, c, c, indexing="ij")
    d = cdist(np.stack([xx, yy, zz], -1).reshape(-1, 3), pts).min(1).reshape(8, 8, 8)
    for k, b in enumerate(cfg.bands):
        np.testing.assert_allclose(g[k], np.minimum(d, b) / b, atol=1e-6)


def test_steps_on_a_tiny_set_lower_the_loss():
    """Adam steps on one fixed tiny batch lower its L1 loss (the training objective)."""
    from meshreg import body
    from meshreg.methods.lvd.data import BodyPool, make_batch

    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    cfg = LvdConfig(grid=16, channels=(8, 16), hidden=64, fourier=3)
    batch = make_batch(BodyPool(2, rng, batch=2), cfg, rng, 2, 256)
    m = LVD(body.rest_vertices(), cfg)
    opt = torch.optim.Adam(m.parameters(), 3e-3)
    losses = []
    for _ in range(25):
        grid, q, vid, target = batch
        loss = (m.step(m.encoder(grid), q, vid) - target).abs().sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.8 * losses[0], losses


def test_train_checkpoint_resume_and_export(tmp_path):
    from meshreg.methods.lvd.infer import load_model
    from meshreg.methods.lvd.train import TrainConfig, export_weights, train

    cfg = TrainConfig(out=str(tmp_path / "run"), steps=4, batch=1, n_query=64, pool=2, ckpt_every=2,
                      model={"grid": 16, "channels": [4, 8], "hidden": 16, "fourier": 2})
    meta = train(cfg, progress=False)
    assert meta["step"] == 4 and (tmp_path / "run" / "loss.png").exists()
    cfg.steps = 6
    meta2 = train(cfg, resume=True, progress=False)
    assert meta2["step"] == 6 and meta2["seconds"] >= meta["seconds"]
    card = export_weights(tmp_path / "run" / "checkpoint.safetensors", tmp_path / "m.safetensors", {"name": "t"})
    model = load_model(str(tmp_path / "m.safetensors"))
    assert model.cfg.grid == 16 and card["steps"] == 6


# ---------------------------------------------------------------- the shipped model

def test_shipped_weights_verify_and_reproduce_the_recorded_prediction():
    from meshreg.methods.lvd.infer import WEIGHTS, load_model, reference_prediction
    from meshreg.weights import load_card

    card = load_card(WEIGHTS)
    model = load_model()
    np.testing.assert_allclose(reference_prediction(model), np.array(card["check"]["values"]), atol=2e-5)


def test_descent_converges_on_a_synthetic_scan():
    """Rest-pose body, 3 mm noise, random facing: the steps shrink and LVD alone lands within a few
    centimetres (measured 30-38 mm on held-out rest-pose scans: see the model card)."""
    from meshreg import prepare
    from meshreg.methods.lvd.infer import load_model, predict
    from meshreg.synth import SynthOptions, body_case
    from meshreg.template import load_template

    case = body_case(4242, SynthOptions(kind="points", n_points=30_000, yaw_deg=None, noise_mm=3.0))
    frame = prepare.make_frame(case.scan)
    target = prepare.prepare_target(case.scan, frame)
    model = load_model()
    verts, conf, info = predict(model, target.points, load_template("anny"))
    steps = info["mean_step"]
    # the default 9 iterations end where the error is lowest; the mean step has shrunk ~15x by then
    assert steps[info["iterations"] - 1] < 0.1 * steps[0] and steps[-1] < 0.01
    err = np.linalg.norm(frame.to_scan(verts) - case.gt, axis=1).mean()
    assert err < 0.08, err
    assert conf.shape == (len(verts),) and 0 <= conf.min() and conf.max() <= 1


def test_register_default_is_hybrid_end_to_end():
    from meshreg import register
    from meshreg.synth import SynthOptions, body_case

    case = body_case(77, SynthOptions(kind="points", n_points=20_000))
    reg = register(case.scan)
    assert reg.method == "hybrid" and reg.vertices.shape == (13718, 3)
    pa = reg.info["prealign"]
    assert pa["hybrid_choice"] in pa["hybrid_scores"] and pa["hybrid_scores"][pa["hybrid_choice"]] == min(pa["hybrid_scores"].values())
    # a full scan near rest: NICP alone runs as the rival only where the fit scores above MILD_FALLBACK_SCORE
    from meshreg.methods import hybrid

    assert pa["anny_max_joint_deg"] < hybrid.MILD_POSE_DEG and pa["scan_one_sidedness"] < hybrid.PARTIAL_SIDEDNESS, pa
    assert ("nicp" in pa["hybrid_scores"]) == (pa["hybrid_scores"]["anny"] > hybrid.MILD_FALLBACK_SCORE), pa
    assert np.linalg.norm(reg.vertices - case.gt, axis=1).mean() < 0.012
    assert not reg.info["fit_quality"]["suspect"] and "second_opinion" not in pa  # a good fit gets no second opinion
    lvd = register(case.scan, method="lvd")
    assert lvd.method == "lvd" and np.isfinite(lvd.vertices).all()


def test_suspect_full_scan_gets_a_second_opinion(monkeypatch):
    """A full scan whose hybrid result is ``suspect`` is registered again with L-BFGS started afresh
    every round (the refinement before session 21), reusing LVD's views, and from its first body with the flip
    and each swap refined fully (None where none explains the scan better); the result explaining the scan best is
    kept (here the first result is declared suspect; measured on the case sets: sparse 7110 20.6 -> 5.8 mm
    and fresh 8001 21.9 -> 5.3 mm by the afresh run, held-out 6022 182.5 -> 2.1 by the full swaps)."""
    from meshreg import api, register
    from meshreg.methods import hybrid
    from meshreg.methods.lvd import infer
    from meshreg.synth import SynthOptions, body_case

    quality, calls = api.fit_quality, []
    monkeypatch.setattr(api, "fit_quality", lambda v, p, n, *body, **kw: {**quality(v, p, n, *body, **kw), "suspect": not calls.append(1) and len(calls) == 1})
    predict, lvd_runs = infer.predict, []
    monkeypatch.setattr(infer, "predict", lambda *a, **k: lvd_runs.append(1) or predict(*a, **k))
    reg = register(body_case(78, SynthOptions(kind="points", n_points=20_000)).scan)
    second = reg.info["prealign"]["second_opinion"]
    scores = (second["kept_curvature_score"], second["afresh_score"], second["full_moves_score"] or np.inf)
    assert np.isfinite(scores[:2]).all() and second["chosen"] == ("kept_curvature", "afresh", "full_moves")[int(np.argmin(scores))], second
    assert (second["full_moves_score"] is None) == (second["full_moves_limb_repairs"] is None), second
    assert "second_opinion" in reg.timings and len(lvd_runs) == len(reg.info["prealign"]["anny_fit_scores"])  # views reused
    assert hybrid.FULL_SCAN_REFINEMENT["scan_keep_curvature"]


def test_a_scan_no_body_explains_gets_no_second_opinion(monkeypatch):
    """A suspect full scan whose result leaves more than ``NOT_A_BODY_SHARE`` of its main points unexplained (here
    declared so) is not run again: no body explains it (a random cloud spent 230 s of 407 on the second opinion and
    kept the same fit); the report says why. The share is computed on the scan's main surface, as the report's."""
    from meshreg import api, register
    from meshreg.methods import hybrid
    from meshreg.synth import SynthOptions, body_case

    import inspect

    quality, seen = api.fit_quality, []

    def declared(*a, **kw):
        q, unexplained = quality(*a, **kw), inspect.signature(quality).bind(*a, **kw).arguments.get("unexplained")
        if unexplained is not None:
            seen.append(len(unexplained))
            q["unexplained_share"] = hybrid.NOT_A_BODY_SHARE + 0.01
        return {**q, "suspect": True}

    monkeypatch.setattr(api, "fit_quality", declared)
    runs, run = [], hybrid._run
    monkeypatch.setattr(hybrid, "_run", lambda *a, **k: runs.append(1) or run(*a, **k))
    case = body_case(78, SynthOptions(kind="points", n_points=20_000))
    reg = register(case.scan)
    second = reg.info["prealign"]["second_opinion"]
    assert second == {"skipped": "not_a_body", "unexplained_share": hybrid.NOT_A_BODY_SHARE + 0.01}, second
    assert len(runs) == 1 and "second_opinion" not in reg.timings and seen, (runs, reg.timings)
    assert np.linalg.norm(reg.vertices - case.gt, axis=1).mean() < 0.012  # the first run's fit, returned as it is


def test_one_sidedness_tells_single_view_scans_from_full_ones():
    """The hybrid's partial-scan test: ~0 on a full scan, ~0.65 on a single view, at any density."""
    from meshreg import prepare
    from meshreg.methods.hybrid import PARTIAL_SIDEDNESS, one_sidedness
    from meshreg.synth import SynthOptions, body_case

    for kind, n in (("points", 5000), ("partial", 5000), ("points", 30_000), ("partial", 30_000)):
        case = body_case(11, SynthOptions(kind=kind, wideness=0.3, yaw_deg=None, n_points=n))
        frame = prepare.make_frame(case.scan, "auto", "z", expected_size_m=1.7)
        target = prepare.prepare_target(case.scan, frame, remove_floor=True, rng=np.random.default_rng(0))
        s = one_sidedness(target.normals)
        assert (s > PARTIAL_SIDEDNESS + 0.2) if kind == "partial" else (s < PARTIAL_SIDEDNESS - 0.2), (kind, n, s)


def test_single_view_rest_pose_keeps_nicp_alone_when_it_barely_moved():
    """On a single view the near-rest NICP-alone rival wins only where it barely moved the template
    (the body stands at rest): the quick bench's rest-pose front view (NICP alone 6.5 mm, the Anny
    path 16.7) picks NICP alone."""
    from meshreg import register
    from meshreg.methods import hybrid
    from meshreg.synth import SynthOptions, body_case

    case = body_case(1051, SynthOptions(kind="partial", n_points=40_000))
    reg = register(case.scan)
    pa = reg.info["prealign"]
    assert pa["scan_one_sidedness"] > hybrid.PARTIAL_SIDEDNESS and pa["camera"] == {"kind": "orthographic"}, pa
    assert pa["hybrid_choice"] == "nicp" and pa["nicp_mean_move_m"] < hybrid.SINGLE_VIEW_MAX_MOVE, pa
    assert np.linalg.norm(reg.vertices - case.gt, axis=1).mean() < 0.01


def test_mirror_vertices_is_the_left_right_symmetry():
    """Each vertex's mirror across x = 0 is a vertex (to 1 mm), and mirroring twice is the identity."""
    from meshreg import body

    m, rest = body.mirror_vertices(), body.rest_vertices()
    assert np.abs(rest[m] * [-1, 1, 1] - rest).max() < 1e-3
    assert (m[m] == np.arange(len(m))).mean() > 0.99


def _vertex_scan(truth):
    """A scan of a body's vertices (V, 3): every third one, with its vertex normal."""
    from meshreg.prepare import target_from_points

    from meshreg import body, geometry

    return target_from_points(points=truth[::3], normals=geometry.vertex_normals(truth, body.faces())[::3])


def _stance_body(stance: str):
    """The mean Anny body in a stance of ``poses.STANCES``: (its parameters, vertices (V, 3), :func:`_vertex_scan` of them)."""
    from meshreg import body, poses
    from meshreg.anny_params import AnnyParams

    labels = body.bone_labels()
    truth_p = AnnyParams.neutral()
    for bone, rv in poses.stance_angles(stance, truth_p.phenotype).items():
        truth_p.pose[labels.index(bone)] = rv
    truth = truth_p.vertices(canonical=True)
    return truth_p, truth, _vertex_scan(truth)


def _crossed_legs(opts):
    """A body with its legs apart (one lifted forward, one out to the side) and Anny fitted to it with
    its legs crossed (each leg on the other's place, as LVD does on some wide poses): (truth vertices
    (V, 3), legs and feet mask (V,), the crossed fit, the scan: every third truth vertex with normals)."""
    from meshreg import anny_fit, body
    from meshreg.anny_params import AnnyParams

    p = AnnyParams.neutral()
    labels = body.bone_labels()
    p.pose[labels.index("upperleg01.L")] = [-0.8, 0.0, 0.0]
    p.pose[labels.index("upperleg01.R")] = [0.0, 0.5, 0.0]
    truth = p.vertices(canonical=True)
    legs = np.isin(body.vertex_parts(), [body.PART_NAMES.index("legs"), body.PART_NAMES.index("feet")])
    crossed_target = truth.copy()
    crossed_target[legs] = truth[body.mirror_vertices()[legs]]
    crossed = anny_fit.fit_correspondences(crossed_target, None, opts)
    scan = _vertex_scan(truth)
    return truth, legs, crossed, scan


def test_repair_uncrosses_crossed_legs(monkeypatch):
    """A body fitted with its legs crossed is uncrossed by the repair's swap stage: the swapped body
    explains the scan better and is nearer the truth. A stage that already ran on the same body and
    kept nothing is not run again (its moves are deterministic): the second pass tries the leg swap only."""
    from meshreg import anny_fit
    from meshreg.api import fit_score
    from meshreg.errors import Deadline
    from meshreg.methods import hybrid

    opts = anny_fit.FitOptions(iters=(10, 20, 30))
    truth, legs, crossed, scan = _crossed_legs(opts)
    s_crossed = fit_score(crossed.vertices(canonical=True), scan.points)
    tried, move = [], hybrid.limb_move
    monkeypatch.setattr(hybrid, "limb_move", lambda params, name, *a: tried.append(name) or move(params, name, *a))
    stages = tuple((name,) for name in hybrid.SWAPS)  # legs, then arms
    fixed, score, kept = hybrid.repair_limbs(crossed, s_crossed, scan, opts, Deadline(), stages=stages)
    err = lambda params: np.linalg.norm(params.vertices(canonical=True) - truth, axis=1)[legs].mean()
    assert kept == ["legs swapped"] and score < 0.7 * s_crossed, (kept, score, s_crossed)
    assert tried == ["legs swapped", "arms swapped", "legs swapped"], tried
    assert err(fixed) < 0.3 * err(crossed), (err(fixed), err(crossed), score, s_crossed)


def test_a_move_hopeless_as_built_is_not_refined(monkeypatch):
    """On a body that is right, swapping its legs crosses them: as built, the swapped body explains the scan more than
    ``START_HOPELESS`` times worse, so it is dropped without a quick refinement (the crossed body's swap, which is
    not, is refined and kept: ``test_repair_uncrosses_crossed_legs``)."""
    from meshreg import anny_fit
    from meshreg.api import fit_score
    from meshreg.errors import Deadline
    from meshreg.methods import hybrid

    from meshreg import body
    from meshreg.anny_params import AnnyParams

    opts = anny_fit.FitOptions(iters=(10, 20, 30))
    right = AnnyParams.neutral()  # _crossed_legs's truth: one leg lifted forward, one out to the side
    labels = body.bone_labels()
    right.pose[labels.index("upperleg01.L")] = [-0.8, 0.0, 0.0]
    right.pose[labels.index("upperleg01.R")] = [0.0, 0.5, 0.0]
    scan = _vertex_scan(right.vertices(canonical=True))
    s_right = fit_score(right.vertices(canonical=True), scan.points)
    swapped = hybrid.limb_move(right, hybrid.SWAPS[0], opts, Deadline())
    assert fit_score(swapped.vertices(canonical=True), scan.points) > hybrid.START_HOPELESS * s_right
    refined, refine = [], hybrid.refined_on_scan
    monkeypatch.setattr(hybrid, "refined_on_scan", lambda *a, **k: refined.append(1) or refine(*a, **k))
    same, score, kept = hybrid.repair_limbs(right, s_right, scan, opts, Deadline(), ((hybrid.SWAPS[0],),), 1)
    assert kept == [] and same is right and not refined


def test_repair_keeps_a_move_only_for_its_minimum_gain(monkeypatch):
    """The repair keeps a move only where it explains the scan better by ``min_gain`` (relative), and
    refines fully only a move whose quick score is below ``slack`` times the body's: the leg swap on
    crossed legs gains some fraction g; asked for g + 0.02 nothing is kept and the body comes back as
    it was; with ``slack`` 0 no move is refined fully."""
    from meshreg import anny_fit
    from meshreg.api import fit_score
    from meshreg.errors import Deadline
    from meshreg.methods import hybrid

    opts = anny_fit.FitOptions(iters=(10, 20, 30), scan_rounds=6)
    truth, legs, crossed, scan = _crossed_legs(opts)
    s_crossed = fit_score(crossed.vertices(canonical=True), scan.points)
    stages = ((hybrid.SWAPS[0],),)
    _, score, kept = hybrid.repair_limbs(crossed, s_crossed, scan, opts, Deadline(), stages, 1)
    gain = 1.0 - score / s_crossed
    assert kept == ["legs swapped"] and gain > 0.1, (kept, gain)
    same, s_same, kept = hybrid.repair_limbs(crossed, s_crossed, scan, opts, Deadline(), stages, 1, min_gain=gain + 0.02)
    assert kept == [] and s_same == s_crossed and same is crossed, kept
    rounds, refine = [], anny_fit.refine_to_scan
    monkeypatch.setattr(anny_fit, "refine_to_scan", lambda p, *a, **k: rounds.append(a[3].scan_rounds) or refine(p, *a, **k))
    _, _, kept = hybrid.repair_limbs(crossed, s_crossed, scan, opts, Deadline(), stages, 1, slack=0.0)
    assert kept == [] and rounds == [hybrid.REPAIR_ROUNDS], (kept, rounds)


def test_kept_swap_is_followed_by_the_resets():
    """A body fitted with its legs crossed and a knee bent that the truth has straight (as the held-out
    5020) gets both repaired by the full scans' swap check under ``REPAIR_SCORE``: the legs swapped
    (measured: legs 895 -> 54 mm), then the lower leg put back at rest (54 -> 13 mm)."""
    from meshreg import anny_fit, body
    from meshreg.api import fit_score
    from meshreg.errors import Deadline
    from meshreg.methods import hybrid

    opts = anny_fit.FitOptions(iters=(10, 20, 30), scan_rounds=6)
    truth, legs, crossed, scan = _crossed_legs(opts)
    crossed.pose[body.bone_labels().index("lowerleg01.R")] = [-1.2, 0.0, 0.0]  # and a knee bent (the left one once uncrossed)
    judge = lambda v: fit_score(v, scan.points)
    s_crossed = judge(crossed.vertices(canonical=True))
    fixed, score, kept = hybrid.check_swaps(crossed, s_crossed, scan, opts, Deadline(), judge, head=False)
    err = lambda params: np.linalg.norm(params.vertices(canonical=True) - truth, axis=1)[legs].mean()
    assert kept == ["legs swapped", "lower leg.L at rest"], kept
    assert err(fixed) < 0.025 and score < 0.2 * s_crossed, (err(fixed), err(crossed), score, s_crossed)


def test_swap_check_resets_the_body_before_a_swap_too():
    """A stride (left leg forward and straight, right knee bent back; the case of meshes 7300) fitted with
    the left knee folded: swapping the legs explains the scan better than that body, and was kept, legs
    ~330 mm off; the swap check now also resets the body before the swap, which explains it better still,
    and keeps that (measured: legs 123 -> 4 mm)."""
    import dataclasses

    from meshreg import anny_fit, body, geometry
    from meshreg.api import fit_score
    from meshreg.errors import Deadline
    from meshreg.methods import hybrid
    from meshreg.prepare import target_from_points
    from meshreg.synth import SynthOptions, body_case

    opts = anny_fit.FitOptions(iters=(10, 20, 30), scan_rounds=6)
    case = body_case(7300, SynthOptions(kind="points", n_points=1000, wideness=0.8, yaw_deg=None))
    truth = anny_fit.fit_correspondences(case.gt, None, opts)
    tv = truth.vertices(canonical=True)
    scan = target_from_points(tv[::3], geometry.vertex_normals(tv, body.faces())[::3])
    folded = dataclasses.replace(truth, pose=truth.pose.copy())
    folded.pose[body.bone_labels().index("lowerleg01.L")] = [2.1, 0.0, 0.17]  # as the hybrid fitted it
    judge = lambda v: fit_score(v, scan.points)
    s_folded = judge(folded.vertices(canonical=True))
    legs = np.isin(body.vertex_parts(), [body.PART_NAMES.index("legs"), body.PART_NAMES.index("feet")])
    err = lambda p: np.linalg.norm(p.vertices(canonical=True) - tv, axis=1)[legs].mean()
    swapped, s_swapped, kept = hybrid.repair_limbs(folded, s_folded, scan, opts, Deadline(), (hybrid.SWAPS,), 1, judge)
    assert kept == ["legs swapped"] and s_swapped < s_folded and err(swapped) > 0.2, (kept, err(swapped))
    fixed, score, kept = hybrid.check_swaps(folded, s_folded, scan, opts, Deadline(), judge, head=False)
    assert kept == ["lower leg.L at rest"] and score < s_swapped and err(fixed) < 0.015, (kept, score, err(fixed))


def test_swap_check_resets_a_folded_knee_without_a_swap():
    """A body fitted with a knee folded (120 degrees) where the truth's leg is straight, as on meshes 7300
    dense (12.8 mm, under ``REPAIR_SCORE``): no swap helps, and the swap check with the head stage (above
    ``HEAD_REPAIR_SCORE``) now resets the limbs turned past ``RESET_MIN_DEG``, which puts the knee back; a
    body with every limb near rest gets no resets."""
    import dataclasses

    from meshreg import anny_fit, body, geometry
    from meshreg.anny_params import AnnyParams
    from meshreg.api import fit_score
    from meshreg.errors import Deadline
    from meshreg.methods import hybrid
    from meshreg.prepare import target_from_points

    opts = anny_fit.FitOptions(iters=(10, 20, 30), scan_rounds=6)
    labels = body.bone_labels()
    truth = AnnyParams.neutral()
    truth.pose[labels.index("upperleg01.L")] = [-0.6, 0.0, 0.0]  # the left leg forward, straight
    tv = truth.vertices(canonical=True)
    scan = target_from_points(tv[::3], geometry.vertex_normals(tv, body.faces())[::3])
    assert hybrid.folded_resets(truth) == ()
    folded = dataclasses.replace(truth, pose=truth.pose.copy())
    folded.pose[labels.index("lowerleg01.L")] = [2.1, 0.0, 0.0]
    assert hybrid.folded_resets(folded) == ("lower leg.L at rest",)
    judge = lambda v: fit_score(v, scan.points)
    s_folded = judge(folded.vertices(canonical=True))
    fixed, score, kept = hybrid.check_swaps(folded, s_folded, scan, opts, Deadline(), judge, head=True)
    legs = np.isin(body.vertex_parts(), [body.PART_NAMES.index("legs"), body.PART_NAMES.index("feet")])
    err = lambda p: np.linalg.norm(p.vertices(canonical=True) - tv, axis=1)[legs].mean()
    assert "lower leg.L at rest" in kept and err(fixed) < 0.01 < err(folded), (kept, err(fixed), err(folded))


def test_reset_stage_puts_back_an_arm_fitted_far_from_its_place():
    """A body whose left arm is fitted raised over the head where the truth holds it down (as on fresh
    wide 8002, arms 100 mm off) is repaired by the reset stage's whole arm at rest: the refinement alone
    cannot bring the arm down through the local minimum, the reset then refined does."""
    from meshreg import anny_fit, body
    from meshreg.anny_params import AnnyParams
    from meshreg.api import fit_score
    from meshreg.errors import Deadline
    from meshreg.methods import hybrid

    opts = anny_fit.FitOptions(iters=(10, 20, 30), scan_rounds=6)
    labels, p = body.bone_labels(), AnnyParams.neutral()
    p.pose[labels.index("upperarm01.L"), 1] = 0.4  # the arm lowered
    p.pose[labels.index("lowerarm01.L"), 1] = -0.5
    truth = p.vertices(canonical=True)
    scan = _vertex_scan(truth)
    wrong = AnnyParams.neutral()
    wrong.pose[labels.index("upperarm01.L"), 1] = -2.2  # raised over the head
    wrong = anny_fit.refine_to_scan(wrong, scan.points, None, None, opts, Deadline(), scan.normals)
    arm = np.isin(body.vertex_parts(), [body.PART_NAMES.index("arms"), body.PART_NAMES.index("hands")])
    err = lambda params: np.linalg.norm(params.vertices(canonical=True) - truth, axis=1)[arm & (truth[:, 0] > 0)].mean()
    s_wrong = fit_score(wrong.vertices(canonical=True), scan.points)
    fixed, score, kept = hybrid.repair_limbs(wrong, s_wrong, scan, opts, Deadline(), (hybrid.RESETS,), 1)
    assert err(wrong) > 0.15 and kept == ["arm.L at rest"], (err(wrong), kept)
    assert err(fixed) < 0.02 and score < 0.5 * s_wrong, (err(fixed), err(wrong), score, s_wrong)


def test_reset_stage_puts_back_a_hand_bent_onto_the_body():
    """A body whose right hand is fitted bent at the wrist, lying on the thigh beside it, where the truth's hangs straight
    (held-out 9909: the hand 120 mm off, the fit explaining the scan as well as a perfect one) is repaired by the reset
    stage's hand at rest; the refinement alone does not unbend it."""
    from meshreg import anny_fit, body
    from meshreg.anny_params import AnnyParams
    from meshreg.api import fit_score
    from meshreg.errors import Deadline
    from meshreg.methods import hybrid

    opts = anny_fit.FitOptions(iters=(10, 20, 30), scan_rounds=6)
    labels = body.bone_labels()
    truth_p = AnnyParams.neutral()
    truth_p.pose[labels.index("upperarm01.R"), 1] = -0.4  # the arm lowered, the elbow bent: no arm or forearm reset gives it
    truth_p.pose[labels.index("lowerarm01.R"), 0] = 0.9
    truth = truth_p.vertices(canonical=True)
    scan = _vertex_scan(truth)
    wrong = dataclasses.replace(truth_p, pose=truth_p.pose.copy())
    wrong.pose[labels.index("wrist.R"), 2] = 1.4  # the hand folded at the wrist
    wrong = anny_fit.refine_to_scan(wrong, scan.points, None, None, opts, Deadline(), scan.normals)
    hand = body.vertex_sided_parts() == body.SIDED_PART_NAMES.index("right hand")
    err = lambda params: np.linalg.norm(params.vertices(canonical=True) - truth, axis=1)[hand].mean()
    s_wrong = fit_score(wrong.vertices(canonical=True), scan.points)
    fixed, score, kept = hybrid.repair_limbs(wrong, s_wrong, scan, opts, Deadline(), (hybrid.RESETS,), 1)
    assert err(wrong) > 0.025 and "hand.R at rest" in kept, (err(wrong), kept)
    assert err(fixed) < 0.01 and score < s_wrong, (err(fixed), err(wrong), score, s_wrong)


def test_exchange_stage_unfolds_an_arm_fitted_as_its_mirror_v():
    """A body whose right hand rests on its hip, the elbow out (held-out hands on hips 10001), fitted with the arm as its
    mirror "V" (the elbow down at the hip, the hand out where the truth's elbow is: the right hand 320 mm off there) is
    repaired by the exchange stage: the refinement alone keeps the wrong V (the arm 322 mm off), the elbow and hand
    exchanged then refined bring it within 50 mm."""
    from meshreg import anny_fit, body, poses
    from meshreg.anny_params import AnnyParams
    from meshreg.api import fit_score
    from meshreg.errors import Deadline
    from meshreg.methods import hybrid

    opts = anny_fit.FitOptions(iters=(10, 20, 30), scan_rounds=6)
    labels = body.bone_labels()
    truth_p = AnnyParams.neutral()
    for bone, rv in poses.stance_angles("hands_on_hips", truth_p.phenotype).items():
        if bone.endswith(".R"):
            truth_p.pose[labels.index(bone)] = rv
    truth = truth_p.vertices(canonical=True)
    scan = _vertex_scan(truth)
    wrong = hybrid.exchange_move(truth_p, "arm.R elbow and hand exchanged", opts, Deadline())  # the mirror V
    wrong = anny_fit.refine_to_scan(wrong, scan.points, None, None, opts, Deadline(), scan.normals)
    arm = np.isin(body.vertex_sided_parts(), [body.SIDED_PART_NAMES.index(n) for n in ("right arm", "right hand")])
    err = lambda params: np.linalg.norm(params.vertices(canonical=True) - truth, axis=1)[arm].mean()
    s_wrong = fit_score(wrong.vertices(canonical=True), scan.points)
    fixed, score, kept = hybrid.repair_limbs(wrong, s_wrong, scan, opts, Deadline(), (hybrid.EXCHANGES,), 1)
    assert err(wrong) > 0.08 and kept == ["arm.R elbow and hand exchanged"], (err(wrong), kept)
    # what is left is the arm's twist about its own axis, which the surface of a bent arm hardly shows
    assert err(fixed) < 0.05 and err(fixed) < 0.15 * err(wrong) and score < s_wrong, (err(fixed), err(wrong), score, s_wrong)



def test_both_arms_fitted_as_mirror_vs_are_exchanged_in_the_local_passes():
    """Hands on hips with both arms fitted as their mirror "V"s (held-out 10944: both exchanges quick-ranked better than
    the body, and the one pass of the limb stages kept one: 49.75 mm, the left hand 293 mm off): a stage keeps one move a
    pass, so the swap check's limb stages run ``LOCAL_PASSES`` passes, the second exchanging the other arm."""
    from meshreg import anny_fit, body
    from meshreg.api import fit_score
    from meshreg.errors import Deadline
    from meshreg.methods import hybrid

    opts = anny_fit.FitOptions(iters=(10, 20, 30), scan_rounds=6)
    truth_p, truth, scan = _stance_body("hands_on_hips")
    wrong = truth_p
    for name in hybrid.EXCHANGES:  # both arms' mirror Vs
        wrong = hybrid.exchange_move(wrong, name, opts, Deadline())
    wrong = anny_fit.refine_to_scan(wrong, scan.points, None, None, opts, Deadline(), scan.normals)
    arms = np.isin(body.vertex_sided_parts(), [body.SIDED_PART_NAMES.index(n) for n in ("left arm", "left hand", "right arm", "right hand")])
    err = lambda params: np.linalg.norm(params.vertices(canonical=True) - truth, axis=1)[arms].mean()
    s_wrong = fit_score(wrong.vertices(canonical=True), scan.points)
    one = hybrid.repair_limbs(wrong, s_wrong, scan, opts, Deadline(), (hybrid.EXCHANGES,), 1)
    both = hybrid.repair_limbs(wrong, s_wrong, scan, opts, Deadline(), (hybrid.EXCHANGES,), hybrid.LOCAL_PASSES)
    assert hybrid.LOCAL_PASSES >= 2 and len(one[2]) == 1 and sorted(both[2]) == sorted(hybrid.EXCHANGES), (one[2], both[2])
    assert err(wrong) > 0.08 and err(both[0]) < 0.05 and err(both[0]) < 0.5 * err(one[0]), (err(wrong), err(one[0]), err(both[0]))


def test_an_exchanged_arm_has_its_hand_at_rest():
    """The exchange puts the arm's hand at rest on its new forearm. Carried over as the fit had it, the hand of a mirror V
    fitted with its wrist folded stayed folded, and the quick ranking, on a subset of the vertices, could not see what the
    fully refined move then kept or lost (held-out hands on hips 11063: the exchange quick-ranked first in every pass and was
    never kept, the right hand 251 mm off, 35.56 mm V2V; the hand at rest in the move, 1.42 mm)."""
    from meshreg import anny_fit, body
    from meshreg.errors import Deadline
    from meshreg.methods import hybrid

    opts = anny_fit.FitOptions(iters=(10, 20, 30), scan_rounds=6)
    truth_p, truth, scan = _stance_body("hands_on_hips")  # its hands at rest
    labels = body.bone_labels()
    name = "arm.R elbow and hand exchanged"
    wrong = hybrid.exchange_move(truth_p, name, opts, Deadline())  # the mirror V ...
    wrong.pose[labels.index("wrist.R")] = (0.0, 0.0, 1.4)  # ... its hand folded at the wrist
    back = hybrid.exchange_move(wrong, name, opts, Deadline())
    hand = body.vertex_sided_parts() == body.SIDED_PART_NAMES.index("right hand")
    err = lambda params: np.linalg.norm(params.vertices(canonical=True) - truth, axis=1)[hand].mean()
    assert np.abs(back.pose[hybrid.descendants("wrist.R")]).max() == 0.0
    refined = anny_fit.refine_to_scan(back, scan.points, None, None, opts, Deadline(), scan.normals)
    # the hand carried over folded, then refined: 52 mm off; at rest: 24 mm (what is left is the arm's own twist)
    assert err(wrong) > 0.2 and err(refined) < 0.035, (err(wrong), err(refined))


def test_an_exchanged_arms_bent_wrist_is_put_at_rest():
    """Held-out hands on hips 11026: both arms exchanged by the repair, the left hand left bent onto the hip (80 mm off,
    18.85 mm V2V). :func:`hands_rested` puts the hand of an exchanged arm at rest and refines the body fully, kept only if it
    explains the scan better; the hand of an arm not exchanged is not tried."""
    from meshreg import anny_fit, body
    from meshreg.api import fit_score
    from meshreg.errors import Deadline
    from meshreg.methods import hybrid

    opts = anny_fit.FitOptions(iters=hybrid.FIT_ITERS, **hybrid.FULL_SCAN_REFINEMENT)  # as the hybrid refines a full scan
    truth_p, truth, scan = _stance_body("hands_on_hips")
    labels = body.bone_labels()
    bent = dataclasses.replace(truth_p, pose=truth_p.pose.copy())
    bent.pose[labels.index("wrist.L")] = (0.0, 0.0, 1.4)  # the left hand bent 80 degrees (refined fully, this scan of
    # the body's own vertices straightens it itself: the test is of the stage, not of the refinement)
    hand = body.vertex_sided_parts() == body.SIDED_PART_NAMES.index("left hand")
    err = lambda params: np.linalg.norm(params.vertices(canonical=True) - truth, axis=1)[hand].mean()
    judge = lambda v: fit_score(v, scan.points)
    s_bent = judge(bent.vertices(canonical=True))
    rested, s, kept = hybrid.hands_rested(bent, s_bent, scan, opts, Deadline(), judge, ["arm.L elbow and hand exchanged"])
    assert kept == ["hand.L at rest"] and s < s_bent, (kept, s, s_bent)
    assert err(bent) > 0.03 and err(rested) < 0.3 * err(bent), (err(bent), err(rested))
    other = hybrid.hands_rested(bent, s_bent, scan, opts, Deadline(), judge, ["arm.R elbow and hand exchanged", "legs swapped"])
    assert "hand.L at rest" not in other[2], other[2]  # only the exchanged arm's hand is put at rest
    assert hybrid.hands_rested(bent, s_bent, scan, opts, Deadline(), judge, ["legs swapped"])[0] is bent


def test_a_body_leaving_a_limbs_worth_of_points_unexplained_gets_the_limb_stages(monkeypatch):
    """Held-out arms crossed 10100 (a mesh scan, ``heldout_combo.py --set stances`` as in session 41, its elbows bent
    sideways: ``poses.HINGED`` empty), refined: its right forearm lies folded onto the face, the hand 184 mm off, yet the
    body explains the scan at 8.8 mm, under every repair threshold, and the swap check's own moves keep nothing. It
    leaves 0.5% of the scan's points farther than 5 cm from it (the truth none), so the swap check goes on to the limb
    stages, whose forearm at rest the refinement lays on its points."""
    from pathlib import Path

    from meshreg import anny_fit, body, poses, prepare
    from meshreg.anny_params import AnnyParams
    from meshreg.api import fit_score
    from meshreg.errors import Deadline
    from meshreg.methods import hybrid
    from meshreg.synth import SynthOptions, body_case

    monkeypatch.setattr(poses, "HINGED", {})  # the stance as it was: the fixture is the body fitted to that scan
    case = body_case(10100, SynthOptions(kind="mesh", stance="arms_crossed", wideness=0.2, yaw_deg=None, noise_mm=3.0))
    target = prepare.prepare_target(case.scan, prepare.frame_for("m", "z"), rng=np.random.default_rng(0))
    state = np.load(Path(__file__).parent / "data" / "arms_crossed_10100_refined.npz")  # the hybrid's body entering the swap check
    fitted = AnnyParams(state["phenotype"], state["pose"], state["rotation"], state["translation"])
    opts = anny_fit.FitOptions(iters=hybrid.FIT_ITERS, **hybrid.FULL_SCAN_REFINEMENT)
    judge = lambda v: fit_score(v, target.points)
    arm = np.isin(body.vertex_sided_parts(), [body.SIDED_PART_NAMES.index(n) for n in ("right arm", "right hand")])
    err = lambda params: np.linalg.norm(params.vertices(canonical=True) - case.gt, axis=1)[arm].mean()
    share = lambda v: hybrid.unexplained_mask(v, target.points).mean()
    score = judge(fitted.vertices(canonical=True))
    assert score < hybrid.HEAD_REPAIR_SCORE and err(fitted) > 0.1, (score, err(fitted))
    assert share(case.gt) < 0.1 * hybrid.UNEXPLAINED_REPAIR_SHARE and share(fitted.vertices(canonical=True)) > hybrid.UNEXPLAINED_REPAIR_SHARE
    fixed, s, kept = hybrid.check_swaps(fitted, score, target, opts, Deadline(), judge, head=False)
    assert kept == ["forearm.R at rest"] and s < score, (kept, s, score)
    assert err(fixed) < 0.02 and share(fixed.vertices(canonical=True)) < 0.1 * hybrid.UNEXPLAINED_REPAIR_SHARE, err(fixed)


def test_refinement_stopped_early_is_the_shorter_refinement():
    """``refine_to_scan``'s ``stop``, asked after each round, ends the refinement there: stopped after
    its second round it is exactly the 2-round refinement (the repair drops its hopeless moves so,
    and the moves it does not drop run as before)."""
    import dataclasses
    from meshreg.prepare import target_from_points

    from meshreg import anny_fit, body, geometry
    from meshreg.anny_params import AnnyParams
    from meshreg.errors import Deadline

    p = AnnyParams.neutral()
    p.pose[body.bone_labels().index("upperarm01.L")] = [0.0, 0.0, 0.7]
    truth = p.vertices(canonical=True)
    scan = target_from_points(points=truth[::3] + 0.01, normals=geometry.vertex_normals(truth, body.faces())[::3])
    opts = anny_fit.FitOptions(scan_rounds=4, vertex_subset=3000)
    asked = []
    stopped = anny_fit.refine_to_scan(AnnyParams.neutral(), scan.points, None, None, opts, Deadline(), scan.normals,
                                      stop=lambda r, params: asked.append(r) or r == 1)
    short = anny_fit.refine_to_scan(AnnyParams.neutral(), scan.points, None, None, dataclasses.replace(opts, scan_rounds=2),
                                    Deadline(), scan.normals)
    assert asked == [0, 1] and len(stopped.info["scan_refinement"]) == 2
    np.testing.assert_array_equal(stopped.vertices(canonical=True), short.vertices(canonical=True))
    assert np.abs(stopped.vertices(canonical=True) - AnnyParams.neutral().vertices(canonical=True)).max() > 0.005  # it moved


def test_full_scan_refinement_slides_further_per_round():
    """The full scans' refinement (``hybrid.FULL_SCAN_REFINEMENT``: scan points matched to the body's
    vertices point to plane as well, the robust scale and the matching reach annealed from 10 and 15 cm)
    brings a body started at rest nearer a posed truth in the same rounds than point to point matching
    with fixed scale (measured on 6 scans from LVD: after 12 rounds 9.8 -> 8.7 mm, 39.6 -> 23.8 mm,
    94.2 -> 40.1 mm); with its options off the refinement is the one before."""
    import dataclasses
    from meshreg.prepare import target_from_points

    from meshreg import anny_fit, body, geometry
    from meshreg.anny_params import AnnyParams
    from meshreg.errors import Deadline
    from meshreg.methods import hybrid

    p = AnnyParams.neutral()
    labels = body.bone_labels()
    p.pose[labels.index("upperarm01.L")] = [0.0, 0.0, 0.6]
    p.pose[labels.index("upperleg01.R")] = [-0.5, 0.0, 0.0]
    p.pose[labels.index("spine02")] = [0.2, 0.1, 0.0]
    truth = p.vertices(canonical=True)
    rng = np.random.default_rng(0)
    scan = target_from_points(points=truth[::3] + rng.normal(size=truth[::3].shape) * 0.002,
                           normals=geometry.vertex_normals(truth, body.faces())[::3])
    err = lambda params: np.linalg.norm(params.vertices(canonical=True) - truth, axis=1).mean()
    old = anny_fit.FitOptions(scan_rounds=5, vertex_subset=3000)
    new = dataclasses.replace(old, **{**hybrid.FULL_SCAN_REFINEMENT, "scan_rounds": 5})
    before = anny_fit.refine_to_scan(AnnyParams.neutral(), scan.points, None, None, old, Deadline(), scan.normals)
    after = anny_fit.refine_to_scan(AnnyParams.neutral(), scan.points, None, None, new, Deadline(), scan.normals)
    start = err(AnnyParams.neutral())
    assert err(after) < 0.8 * err(before) < 0.8 * start, (err(after), err(before), start)
    off = dataclasses.replace(new, scan_plane_both=False, scan_sigma_start=0.0, scan_reach_start=0.0, scan_precondition=False,
                              scan_keep_curvature=False)
    again = anny_fit.refine_to_scan(AnnyParams.neutral(), scan.points, None, None, off, Deadline(), scan.normals)
    np.testing.assert_array_equal(again.vertices(canonical=True), before.vertices(canonical=True))


def test_preconditioned_refinement_gets_nearer_in_the_same_rounds():
    """L-BFGS on the variables scaled by ``_Problem.scales`` (each moving the body about alike) brings a
    body of the right shape started at rest nearer a posed truth in the same rounds of the full scans'
    refinement than on the raw variables (measured on 6 scans from LVD's explained body after 24 rounds:
    median 10.3 -> 7.6 mm, better on all 6), and so does its keeping the curvature pairs from round to
    round against starting afresh each round; the scales are finite and positive, 1 for the
    translation. (With the phenotype far off as well, 240 mm at the start, it is slower: 12.4 -> 19.7 mm
    after 12 rounds; the hybrid starts from LVD's explained phenotype.)"""
    import dataclasses
    from meshreg.prepare import target_from_points

    from meshreg import anny_fit, body, geometry
    from meshreg.anny_params import AnnyParams
    from meshreg.errors import Deadline
    from meshreg.methods import hybrid

    p = AnnyParams.neutral()
    labels = body.bone_labels()
    p.pose[labels.index("upperarm01.L")] = [0.0, 0.0, 0.6]
    p.pose[labels.index("lowerarm01.R")] = [0.0, 0.5, 0.3]
    p.pose[labels.index("upperleg01.R")] = [-0.5, 0.0, 0.0]
    truth = p.vertices(canonical=True)
    rng = np.random.default_rng(1)
    scan = target_from_points(points=truth[::3] + rng.normal(size=truth[::3].shape) * 0.002,
                           normals=geometry.vertex_normals(truth, body.faces())[::3])
    err = lambda params: np.linalg.norm(params.vertices(canonical=True) - truth, axis=1).mean()
    on = anny_fit.FitOptions(**{**hybrid.FULL_SCAN_REFINEMENT, "scan_rounds": 12})
    unscaled, afresh = (dataclasses.replace(on, **{k: False}) for k in ("scan_precondition", "scan_keep_curvature"))
    fits = [anny_fit.refine_to_scan(AnnyParams.neutral(), scan.points, None, None, o, Deadline(), scan.normals) for o in (on, unscaled, afresh)]
    errs = [err(f) for f in fits]
    assert errs[0] < 0.85 * errs[1] < 0.1 * err(AnnyParams.neutral()), errs
    # L-BFGS keeping its curvature pairs from round to round (once the robust scale and reach stop annealing)
    # against L-BFGS afresh each round (measured on the 24 full scans of case_set.py, the first refinement,
    # 24 rounds: median 7.79 -> 6.41 mm, better on 16, worse on 5, all bodies 20-460 mm off)
    assert errs[0] < 0.9 * errs[2], errs  # 2.06 against 2.58 mm
    scales = anny_fit._Problem(AnnyParams.neutral(), on).scales()
    assert float(scales["trans"]) == 1.0
    for k in ("pose", "rot", "u"):
        assert torch.isfinite(scales[k]).all() and (scales[k] > 0).all(), k


def test_preconditioning_keeps_the_minimum():
    """A rigid motion of the body is recovered exactly with or without the scaled variables (the
    scaling changes L-BFGS's path, not what it minimises), and the problem's variables stay leaves."""
    from meshreg import anny_fit
    from meshreg.anny_params import AnnyParams

    p = AnnyParams.neutral()
    p.pose[5] = [0.1, 0.0, 0.0]
    moved = AnnyParams(p.phenotype, p.pose, np.array([0.0, 0.0, 0.3]), np.array([0.05, -0.02, 0.01]))
    target = torch.as_tensor(moved.vertices(canonical=True))
    out = []
    for scaled in (False, True):
        prob = anny_fit._Problem(p, anny_fit.FitOptions())
        prob.run(lambda v: (v - target).square().sum(-1).mean(), ["rot", "trans"], None, 100,
                 scales=prob.scales() if scaled else None)
        assert prob.rot.is_leaf and prob.trans.is_leaf
        out.append(np.concatenate([prob.rot.detach().numpy(), prob.trans.detach().numpy()]))
    np.testing.assert_allclose(out[1], out[0], atol=1e-6)
    np.testing.assert_allclose(out[0], [0.0, 0.0, 0.3, 0.05, -0.02, 0.01], atol=1e-6)


def test_repair_flips_a_body_fitted_facing_backwards():
    """A body fitted facing the wrong way (its skeleton mirrored onto the scan's, as a front-to-back
    confusion of LVD leaves it) is turned round by the repair's flip: the flipped body explains the
    scan better and is nearer the truth."""
    from meshreg import anny_fit, body
    from meshreg.anny_params import AnnyParams
    from meshreg.api import fit_score
    from meshreg.errors import Deadline
    from meshreg.methods import hybrid

    p = AnnyParams.neutral()  # one leg forward, one arm out: not left-right symmetric
    labels = body.bone_labels()
    p.pose[labels.index("upperleg01.L")] = [-0.7, 0.0, 0.0]
    p.pose[labels.index("lowerleg01.L")] = [0.6, 0.0, 0.0]
    p.pose[labels.index("upperarm01.R")] = [0.0, 0.6, 0.0]
    truth = p.vertices(canonical=True)
    scan = _vertex_scan(truth)
    opts = anny_fit.FitOptions(scan_rounds=4)
    backwards = hybrid.limb_move(p, hybrid.FLIP, opts, Deadline())  # the wrong facing, on the true skeleton
    backwards = anny_fit.refine_to_scan(backwards, scan.points, None, None, opts, Deadline(), scan.normals)
    s_back = fit_score(backwards.vertices(canonical=True), scan.points)
    fixed, score, kept = hybrid.repair_limbs(backwards, s_back, scan, opts, Deadline(), stages=((hybrid.FLIP,),), passes=2)
    err = lambda params: np.linalg.norm(params.vertices(canonical=True) - truth, axis=1).mean()
    assert kept == [hybrid.FLIP] and score < 0.7 * s_back, (kept, score, s_back)
    assert err(fixed) < 0.3 * err(backwards), (err(fixed), err(backwards), score, s_back)
    assert (body.mirror_bones()[body.mirror_bones()] == np.arange(len(labels))).all()
    assert labels[body.mirror_bones()[labels.index("upperleg01.L")]] == "upperleg01.R"


def test_repair_turns_round_an_upper_body_fitted_facing_backwards():
    """A body whose upper body alone was fitted facing the wrong way (the spine twisted round on the hips, the
    arms on each other's side, as a front-to-back confusion of LVD above the hips leaves it; fresh wide 8004)
    is put right by the repair's upper-body turn: it explains the scan better and is nearer the truth."""
    from meshreg import anny_fit, body
    from meshreg.anny_params import AnnyParams
    from meshreg.api import fit_score
    from meshreg.errors import Deadline
    from meshreg.methods import hybrid

    p = AnnyParams.neutral()  # a leg forward, one arm out, the other down: not left-right symmetric
    labels = body.bone_labels()
    p.pose[labels.index("upperleg01.L")] = [-0.7, 0.0, 0.0]
    p.pose[labels.index("upperarm01.R")] = [0.0, 0.6, 0.0]
    p.pose[labels.index("upperarm01.L")] = [0.0, 0.0, -0.5]
    truth = p.vertices(canonical=True)
    scan = _vertex_scan(truth)
    opts = anny_fit.FitOptions(scan_rounds=4)
    twisted = hybrid.limb_move(p, hybrid.UPPER_FLIP, opts, Deadline())  # the wrong upper body, on the true skeleton
    twisted = anny_fit.refine_to_scan(twisted, scan.points, None, None, opts, Deadline(), scan.normals)
    s_twisted = fit_score(twisted.vertices(canonical=True), scan.points)
    fixed, score, kept = hybrid.repair_limbs(twisted, s_twisted, scan, opts, Deadline(), stages=((hybrid.UPPER_FLIP,),), passes=2)
    err = lambda params, part=None: np.linalg.norm(params.vertices(canonical=True) - truth, axis=1)[
        slice(None) if part is None else body.vertex_parts() == body.PART_NAMES.index(part)].mean()
    assert kept == [hybrid.UPPER_FLIP] and score < 0.7 * s_twisted, (kept, score, s_twisted)
    assert err(twisted, "head") > 0.05 and err(fixed, "head") < 0.02, (err(fixed, "head"), err(twisted, "head"))
    assert err(fixed) < 0.05 * err(twisted), (err(fixed), err(twisted), score, s_twisted)  # measured 7 mm, from 345


def test_repair_points_a_limb_fitted_far_from_its_points_at_them():
    """A body fitted with an arm hanging at its side where the truth's is raised (the arm held by the torso's
    points it lies on, its own points explained by nothing; unseen wide 8203) has that arm pointed at the
    points it leaves unexplained (``REACHES``): the move is kept, the score drops and the arm comes near the
    truth. A body that explains the whole scan gets no such move."""
    from meshreg import anny_fit, body
    from meshreg.anny_params import AnnyParams
    from meshreg.api import fit_score
    from meshreg.errors import Deadline
    from meshreg.methods import hybrid

    labels = body.bone_labels()
    p = AnnyParams.neutral()
    p.pose[labels.index("upperleg01.R")] = [-0.5, 0.0, 0.0]
    p.pose[labels.index("upperarm01.L")] = [0.0, -1.4, 0.0]  # raised above the shoulder
    truth = p.vertices(canonical=True)
    scan = _vertex_scan(truth)
    opts = anny_fit.FitOptions(scan_rounds=4)
    assert all(hybrid.limb_move(p, m, opts, Deadline(), scan.points) is None for m in hybrid.REACHES)
    hanging = AnnyParams.neutral()
    hanging.pose[:] = p.pose
    hanging.pose[labels.index("upperarm01.L")] = [0.0, 0.6, 0.0]  # down along the torso
    hanging = anny_fit.refine_to_scan(hanging, scan.points, None, None, opts, Deadline(), scan.normals)
    s_hanging = fit_score(hanging.vertices(canonical=True), scan.points)
    fixed, score, kept = hybrid.repair_limbs(hanging, s_hanging, scan, opts, Deadline(), stages=(hybrid.REACHES,), passes=1)
    arm = np.isin(body.vertex_parts(), [body.PART_NAMES.index("arms"), body.PART_NAMES.index("hands")])
    err = lambda params: np.linalg.norm(params.vertices(canonical=True) - truth, axis=1)[arm].mean()
    assert kept == ["arm.L to the unexplained points"] and score < 0.7 * s_hanging, (kept, score, s_hanging)
    assert err(fixed) < 0.2 * err(hanging), (err(fixed), err(hanging))  # measured 11 mm, from 322 (score 70.0 -> 6.5 mm)


def test_head_repair_on_a_single_view():
    """A body fitted with its head turned (as it often is on a single view seen from behind, where
    LVD is weakest) has its head put back at rest and refined on the visible side alone: it
    explains the scan better and its head is nearer the truth."""
    from meshreg.prepare import target_from_points

    from meshreg import anny_fit, body, geometry
    from meshreg.anny_params import AnnyParams
    from meshreg.api import fit_score
    from meshreg.errors import Deadline
    from meshreg.methods import hybrid
    from meshreg.synth import visible_from

    labels = body.bone_labels()
    p = AnnyParams.neutral()
    p.pose[labels.index("upperarm01.L")] = [0.0, 0.0, 0.4]
    p.pose[labels.index("neck01")] = [0.1, 0.0, 0.0]
    truth = p.vertices(canonical=True)
    normals = geometry.vertex_normals(truth, body.faces())
    seen = visible_from(truth, normals, 90.0)  # from behind (Anny faces -y), as a depth camera would
    scan = target_from_points(points=truth[seen], normals=normals[seen])
    turned = AnnyParams.neutral()
    turned.pose[:] = p.pose
    turned.pose[labels.index("neck02")] = [0.0, 0.0, 0.5]
    turned.pose[labels.index("head")] = [0.0, 0.0, 0.3]
    opts = anny_fit.FitOptions(scan_rounds=4, scan_normal_match=True)
    s_turned = fit_score(turned.vertices(canonical=True), scan.points)
    fixed, score, kept = hybrid.repair_limbs(turned, s_turned, scan, opts, Deadline(), stages=((hybrid.HEAD_RESET,),), passes=1)
    head = body.vertex_parts() == body.PART_NAMES.index("head")
    err = lambda params: np.linalg.norm(params.vertices(canonical=True) - truth, axis=1)[head].mean()
    assert kept == [hybrid.HEAD_RESET] and score < s_turned, (kept, score, s_turned)
    assert err(fixed) < 0.3 * err(turned), (err(fixed), err(turned))


def test_arm_reset_on_a_single_view():
    """A body fitted with its forearm folded forward, out of a rear camera's sight, where the truth's hangs
    at its side (a local minimum: refined, the body explains the view 40 mm badly), has the arm put back
    at rest by the single views' reset stage (``SINGLE_VIEW_RESETS``), judged by ``view_score``: the move
    is kept, the score drops and the forearm comes near the truth."""
    from meshreg.prepare import target_from_points

    from meshreg import anny_fit, body, geometry
    from meshreg.anny_params import AnnyParams
    from meshreg.api import view_score
    from meshreg.errors import Deadline
    from meshreg.methods import hybrid
    from meshreg.synth import visible_from

    labels = body.bone_labels()
    p = AnnyParams.neutral()
    p.pose[labels.index("lowerarm01.R")] = [0.0, 0.0, 0.15]
    truth = p.vertices(canonical=True)
    faces = body.faces()
    normals = geometry.vertex_normals(truth, faces)
    seen = visible_from(truth, normals, 90.0)  # from behind (Anny faces -y)
    scan = target_from_points(points=truth[seen], normals=normals[seen])
    bent = AnnyParams.neutral()
    bent.pose[:] = p.pose
    bent.pose[labels.index("lowerarm01.R")] = [-1.6, 0.0, 0.0]  # the elbow folded 90 degrees, the forearm forward, hidden
    judge = lambda v: view_score(v, faces, scan.points, scan.camera)
    opts = anny_fit.FitOptions(scan_rounds=4, scan_normal_match=True)
    bent = anny_fit.refine_to_scan(bent, scan.points, None, None, opts, normals=scan.normals)  # as the hybrid has it
    s_bent = judge(bent.vertices(canonical=True))
    fixed, score, kept = hybrid.repair_limbs(bent, s_bent, scan, opts, Deadline(), stages=(hybrid.SINGLE_VIEW_RESETS,), passes=1,
                                             judge=judge)
    arm = np.isin(body.dominant_bones(), hybrid.descendants("lowerarm01.R"))
    err = lambda params: np.linalg.norm(params.vertices(canonical=True) - truth, axis=1)[arm].mean()
    assert kept in (["forearm.R at rest"], ["arm.R at rest"]) and score < 0.2 * s_bent, (kept, score, s_bent)
    assert err(fixed) < 0.2 * err(bent), (err(fixed), err(bent))


def test_single_view_flip_is_refined_however_it_scores_as_built(monkeypatch):
    """Held-out single view 10201 of hands behind the head (``case_set.py --set stance_views`` as in session 41, its
    elbows bent sideways: ``poses.HINGED`` empty) is fitted facing backwards, 182 mm off. Its facing flip as built scores
    2.7 times the body (the raised arms fitted from rest to the mirrored skeleton come out far off), where
    ``START_HOPELESS`` would drop it unrefined; the single views refine it (``SINGLE_VIEW_ANY_START``), and refined it
    explains the view far better and is kept (20 mm)."""
    from meshreg import api, poses
    from meshreg.synth import SynthOptions, body_case

    monkeypatch.setattr(poses, "HINGED", {})

    case = body_case(10201, SynthOptions(kind="partial", n_points=40_000, noise_mm=3.0, yaw_deg=None, stance="hands_behind_head"))
    reg = api.register(case.scan, seed=0)
    v2v = np.linalg.norm(reg.vertices - case.gt, axis=1).mean()
    assert "facing flipped" in reg.info["prealign"]["limb_repairs"] and v2v < 0.04, (reg.info["prealign"]["limb_repairs"], v2v)


def test_single_view_repair_flips_a_body_fitted_facing_backwards():
    """On a single view seen from the front a body fitted facing the other way (its skeleton mirrored, as LVD's
    front-to-back confusion leaves it; fresh 9406: 385.8 mm) is turned round by the single views' first stage,
    judged by ``view_score`` with the single views' tie: the flip is kept, the score drops, the body comes near
    the truth."""
    from meshreg.prepare import target_from_points

    from meshreg import anny_fit, body, geometry
    from meshreg.anny_params import AnnyParams
    from meshreg.api import view_score
    from meshreg.errors import Deadline
    from meshreg.methods import hybrid
    from meshreg.synth import visible_from

    labels = body.bone_labels()
    p = AnnyParams.neutral()  # one leg forward, one arm out: not left-right symmetric
    p.pose[labels.index("upperleg01.L")] = [-0.7, 0.0, 0.0]
    p.pose[labels.index("lowerleg01.L")] = [0.6, 0.0, 0.0]
    p.pose[labels.index("upperarm01.R")] = [0.0, 0.6, 0.0]
    truth = p.vertices(canonical=True)
    faces = body.faces()
    normals = geometry.vertex_normals(truth, faces)
    seen = visible_from(truth, normals, -70.0)  # from the front and a little to the side (Anny faces -y)
    scan = target_from_points(points=truth[seen], normals=normals[seen])
    judge = lambda v: view_score(v, faces, scan.points, scan.camera)
    opts = anny_fit.FitOptions(scan_rounds=4, scan_normal_match=True)
    backwards = hybrid.limb_move(p, hybrid.FLIP, opts, Deadline())  # the wrong facing, on the true skeleton
    backwards = anny_fit.refine_to_scan(backwards, scan.points, None, None, opts, normals=scan.normals)  # as the hybrid has it
    s_back = judge(backwards.vertices(canonical=True))
    assert hybrid.SINGLE_VIEW_STAGES[0] == (hybrid.FLIP,)
    fixed, score, kept = hybrid.repair_limbs(backwards, s_back, scan, opts, Deadline(), stages=hybrid.SINGLE_VIEW_STAGES[:1],
                                             passes=1, judge=judge, tie=hybrid.SINGLE_VIEW_TIE)
    err = lambda params: np.linalg.norm(params.vertices(canonical=True) - truth, axis=1).mean()
    assert kept == [hybrid.FLIP] and score < 0.7 * s_back, (kept, score, s_back)
    assert err(fixed) < 0.3 * err(backwards), (err(fixed), err(backwards), score, s_back)


def test_single_view_tie_keeps_the_reset_farthest_toward_rest(monkeypatch):
    """``repair_limbs``'s ``tie`` (single views): among the resets quick-scored within ``1 + tie`` of the best of the body
    and the moves, the one
    taking the body farthest toward rest is refined fully and kept if it stays within ``1 + tie``; one beyond it is
    not; another move (a reach) is kept only if better; with no tie, the strictly better quick score rules as before.
    (The moves and scores are stand-ins: this is the choice alone; ``test_arm_reset_on_a_single_view`` the moves.)"""
    import dataclasses
    import types

    from meshreg import anny_fit, body
    from meshreg.errors import Deadline
    from meshreg.methods import hybrid

    labels = body.bone_labels()
    pose = np.zeros((len(labels), 3))
    pose[labels.index("upperarm01.L"), 1] = 1.0  # the left arm far from rest (where the view cannot see it)
    pose[labels.index("lowerarm01.L"), 0] = 0.2
    pose[labels.index("lowerarm01.R"), 0] = 0.3

    @dataclasses.dataclass
    class Body:  # a score in place of the vertices
        pose: np.ndarray
        score: float
        name: str = "body"
        info: dict = dataclasses.field(default_factory=dict)

        def vertices(self, canonical=True):
            return np.array([[self.score]])

    quick = {"forearm.L at rest": 10.2, "forearm.R at rest": 9.9, "arm.L at rest": 10.3, "arm.R at rest": 12.0,
             hybrid.REACHES[0]: 9.0}
    full = dict(quick)

    def move(params, name, opts, deadline, points=None):
        out = Body(params.pose.copy(), quick[name], name)
        if name in hybrid.RESET_TOP:
            out.pose[hybrid.descendants(hybrid.RESET_TOP[name])] = 0.0
        return out

    def refined(moved, target, opts, deadline, stop=None):
        s = quick[moved.name] if opts.scan_rounds == hybrid.REPAIR_ROUNDS else full[moved.name]
        return Body(moved.pose, s, moved.name, {"scan_refinement": [{}] * opts.scan_rounds})

    monkeypatch.setattr(hybrid, "limb_move", move)
    monkeypatch.setattr(hybrid, "refined_on_scan", refined)
    judge = lambda v: float(v[0, 0])
    start, opts, scan = Body(pose, 10.0), anny_fit.FitOptions(), types.SimpleNamespace(points=None)
    assert hybrid.rest_gain(start, "arm.L at rest") == pytest.approx(1.04) and hybrid.rest_gain(start, hybrid.REACHES[0]) == 0.0
    repair = lambda stage, tie: hybrid.repair_limbs(start, 10.0, scan, opts, Deadline(), (stage,), 1, judge, tie=tie)[1:]
    resets = hybrid.SINGLE_VIEW_RESETS
    assert repair(resets, 0.0) == (9.9, ["forearm.R at rest"])  # the strictly better quick score, as before
    full["arm.L at rest"] = 10.4
    assert repair(resets, 0.05) == (10.4, ["arm.L at rest"])  # within the tie, the farthest toward rest
    full["arm.L at rest"] = 10.6
    assert repair(resets, 0.05) == (10.0, [])  # refined fully, no longer within it
    quick["forearm.R at rest"] = full["forearm.R at rest"] = 9.0
    assert repair(resets, 0.05) == (9.0, ["forearm.R at rest"])  # the band is around the best: alone in it
    quick[hybrid.REACHES[0]] = full[hybrid.REACHES[0]] = 10.3
    assert repair((hybrid.REACHES[0],), 0.05) == (10.0, [])  # a move other than a reset: only if better


def test_single_view_refinement_keeps_the_truth():
    """Refined on a single view seen from behind, starting at the truth, the body stays there: only
    the vertices its camera could see are matched to the scan (matching the occluded ones pulled them
    onto whatever hides them, and the body drifted 12-31 mm away on dev views). The single-view score
    ranks the truth above the same body with its head turned."""
    import dataclasses
    from meshreg.prepare import target_from_points

    from meshreg import anny_fit, body, geometry
    from meshreg.api import view_score
    from meshreg.synth import body_case, SynthOptions

    case = body_case(6032, SynthOptions(kind="partial", wideness=0.35, yaw_deg=None, noise_mm=3.0, n_points=20_000))
    truth = anny_fit.fit_correspondences(case.gt, None, anny_fit.FitOptions())  # the case's own parameters
    scan = target_from_points(points=case.scan.points, normals=case.scan.normals)
    err = lambda params: np.linalg.norm(params.vertices(canonical=True) - case.gt, axis=1).mean()
    assert err(truth) < 0.003
    refined = anny_fit.refine_to_scan(truth, scan.points, None, None, anny_fit.FitOptions(scan_normal_match=True),
                                      normals=scan.normals)
    assert err(refined) < 0.005, err(refined)  # 2.3 mm; before, 8.2
    turned = dataclasses.replace(truth, pose=truth.pose.copy())
    turned.pose[body.bone_labels().index("neck01"), 2] += 0.6
    score = lambda params: view_score(params.vertices(canonical=True), body.faces(), scan.points, scan.camera)
    assert score(truth) < score(turned), (score(truth), score(turned))


def test_head_turned_the_other_way_on_a_full_scan():
    """A full scan whose fitted head is turned as far the wrong way as the truth's is the right way
    (as LVD leaves some wide poses): the head stage keeps the mirrored head, the score drops and the
    head comes near the truth. The move itself mirrors the neck and head's turn and tilt alone."""
    from meshreg.prepare import target_from_points

    from meshreg import anny_fit, body, geometry
    from meshreg.anny_params import AnnyParams
    from meshreg.api import fit_score
    from meshreg.errors import Deadline
    from meshreg.methods import hybrid

    labels = body.bone_labels()
    p = AnnyParams.neutral()
    p.pose[labels.index("upperarm01.L")] = [0.0, 0.0, 0.4]
    p.pose[labels.index("neck01")] = [0.1, 0.05, 0.35]
    p.pose[labels.index("head")] = [0.0, 0.0, 0.25]
    truth = p.vertices(canonical=True)
    scan = target_from_points(points=truth, normals=geometry.vertex_normals(truth, body.faces()))
    wrong = hybrid.limb_move(p, hybrid.HEAD_MIRROR, None, None)
    moved = np.flatnonzero(np.any(wrong.pose != p.pose, axis=1))
    assert {labels[i] for i in moved} == {"neck01", "head"}
    assert np.allclose(wrong.pose[labels.index("neck01")], [0.1, -0.05, -0.35])
    opts = anny_fit.FitOptions(scan_rounds=4)
    s_wrong = fit_score(wrong.vertices(canonical=True), scan.points)
    fixed, score, kept = hybrid.repair_limbs(wrong, s_wrong, scan, opts, Deadline(), stages=(hybrid.HEAD_STAGE,), passes=1)
    head = body.vertex_parts() == body.PART_NAMES.index("head")
    err = lambda params: np.linalg.norm(params.vertices(canonical=True) - truth, axis=1)[head].mean()
    assert kept == [hybrid.HEAD_MIRROR] and score < s_wrong, (kept, score, s_wrong)
    assert err(fixed) < 0.2 * err(wrong), (err(fixed), err(wrong))

def test_repair_moves():
    """A reset move puts the knee and everything below it at rest and nothing else; the bone
    tree's descendants are the limb's."""
    from meshreg import body
    from meshreg.anny_params import AnnyParams
    from meshreg.methods import hybrid

    labels = body.bone_labels()
    below = [labels[i] for i in hybrid.descendants("lowerleg01.L")]
    assert "foot.L" in below and "lowerleg01.L" in below and not any(b.endswith(".R") or b.startswith("upperleg") for b in below)
    p = AnnyParams.neutral()
    p.pose[:] = 0.1
    moved = hybrid.limb_move(p, "lower leg.L at rest", None, None)
    zero = np.flatnonzero(np.all(moved.pose == 0, axis=1))
    assert set(zero) == set(hybrid.descendants("lowerleg01.L")) and np.all(p.pose == 0.1)
    head = hybrid.limb_move(p, hybrid.HEAD_RESET, None, None)
    zero = {labels[i] for i in np.flatnonzero(np.all(head.pose == 0, axis=1))}
    assert zero == {"neck01", "neck02", "neck03", "head", "eye.L", "eye.R"}, zero


def test_swap_check_refines_a_nearly_as_good_swap_on_a_poor_body(monkeypatch):
    """Above ``HEAD_REPAIR_SCORE`` the swap check refines a swap quick-ranked within ``REPAIR_SLACK`` of the
    body and keeps it by ``REPAIR_MIN_GAIN`` (held-out 5020: swapped legs quick-scored 14.82 against the body's
    14.64 mm, refined fully 10.1 mm, then 1.4 mm V2V with a reset; without it 47.6 mm); a body under it keeps the
    strict ranking (a rest pose's mirrored legs rank near the body: no full refinement there)."""
    import types

    from meshreg.anny_params import AnnyParams
    from meshreg.methods import hybrid

    calls = []

    def recorded(params, score, target, opts, deadline, stages=None, passes=3, judge=None, slack=1.0, min_gain=0.0):
        calls.append((stages, slack, min_gain))
        return params, score, []

    monkeypatch.setattr(hybrid, "repair_limbs", recorded)
    body = AnnyParams.neutral()
    explained = types.SimpleNamespace(points=body.vertices(canonical=True))  # a scan the body explains: no limb stages
    for head, slack, gain in ((True, hybrid.REPAIR_SLACK, hybrid.REPAIR_MIN_GAIN), (False, 1.0, 0.0)):
        calls.clear()
        hybrid.check_swaps(body, 0.012, explained, None, None, None, head=head)
        assert all(c[0] != hybrid.LOCAL_STAGES for c in calls), calls
        assert calls[0] == ((hybrid.SWAPS,), slack, gain), calls
        assert ((hybrid.HEAD_STAGE,), 1.0, 0.0) in calls if head else all(c[0] != (hybrid.HEAD_STAGE,) for c in calls)


def test_a_phenotype_stuck_in_a_local_minimum_is_restarted_from_the_mean():
    """Held-out walking mesh 11002: a child (age 0.14, height 0.81) fitted as a short old adult (age 0.87, height and
    weight 0) scored 14.2 mm before NICP and 16.7 mm V2V after it. Refined from that phenotype on its own vertices, the body
    stays 16 mm off, still old; :func:`phenotype_restarted` refines it from the mean phenotype, the pose kept, and keeps the
    better."""
    import dataclasses

    from meshreg import anny_fit, body, poses
    from meshreg.anny_params import AnnyParams
    from meshreg.api import fit_score
    from meshreg.errors import Deadline
    from meshreg.methods import hybrid

    opts = anny_fit.FitOptions(iters=hybrid.FIT_ITERS, **hybrid.FULL_SCAN_REFINEMENT)  # the restart needs the annealing
    labels = body.bone_labels()
    truth_p = AnnyParams.neutral()
    truth_p.phenotype = np.array([0.5554, 0.1373, 0.6242, 0.2969, 0.8091, 0.7541])
    for bone, rv in poses.stance_angles("walking", truth_p.phenotype).items():
        truth_p.pose[labels.index(bone)] = rv
    truth = truth_p.vertices(canonical=True)
    scan = _vertex_scan(truth)
    wrong = dataclasses.replace(truth_p, phenotype=np.array([1.0, 0.8676, 0.5802, 0.0, 0.0, 0.3552]), pose=truth_p.pose.copy())
    wrong = anny_fit.refine_to_scan(wrong, scan.points, None, None, opts, Deadline(), scan.normals)
    judge = lambda v: fit_score(v, scan.points)
    err = lambda p: np.linalg.norm(p.vertices(canonical=True) - truth, axis=1).mean()
    s_wrong = judge(wrong.vertices(canonical=True))
    fixed, s, kept = hybrid.phenotype_restarted(wrong, s_wrong, scan, opts, Deadline(), judge)
    # measured: 15.9 mm off, scoring 10.9 mm (the truth 0.0); restarted 1.0 mm off, 3.1 mm, age 0.16 and height 0.73
    assert err(wrong) > 0.01 and fixed.phenotype[1] < 0.3 < wrong.phenotype[1], (err(wrong), wrong.phenotype, fixed.phenotype)
    assert kept and s < 0.5 * s_wrong and err(fixed) < 0.2 * err(wrong), (err(wrong), err(fixed), s_wrong, s)


def test_lvd_views_explained_on_both_cores_as_here():
    """The hybrid explains LVD's views by Anny on both cores (``parallel.map_tasks``: one torch thread each, the second
    view in a forked helper where it may): the bodies are those of the fits made here one after the other, to the bit."""
    from meshreg import anny_fit, parallel
    from meshreg.anny_params import AnnyParams

    rng = np.random.default_rng(3)
    truth = AnnyParams.neutral().vertices(canonical=True)
    views = [(truth + rng.normal(scale=0.01, size=truth.shape), rng.uniform(0.2, 1.0, len(truth))) for _ in range(2)]
    fo = anny_fit.FitOptions(iters=(4, 6, 8))
    fit = lambda view: anny_fit.fit_correspondences(view[0], view[1], fo).pose
    here = [fit(v) for v in views]
    shared = parallel.map_tasks(fit, views)
    assert all(np.array_equal(a, b) for a, b in zip(here, shared))


def test_mirrored_arm_move_puts_an_arm_where_the_other_one_mirrored_is():
    """The single views' mirrored-arm move: a body whose left arm is fitted raised over the head while its right one hangs at
    rest gets its left arm at rest too (the right one mirrored across the body's midplane), within 2 cm at every joint of
    the arm and hand; the right arm and the rest of the body stay where they were."""
    from meshreg import anny_fit, body
    from meshreg.anny_params import AnnyParams
    from meshreg.errors import Deadline
    from meshreg.methods import hybrid

    labels, truth = body.bone_labels(), AnnyParams.neutral()
    wrong = dataclasses.replace(truth, pose=truth.pose.copy())
    wrong.pose[labels.index("upperarm01.L"), 1] = -2.2  # raised over the head
    wrong.pose[labels.index("lowerarm01.L"), 0] = 1.0
    arm, other = hybrid.descendants("upperarm01.L"), hybrid.descendants("upperarm01.R")
    err = lambda p, bones: np.linalg.norm(p.joints(canonical=True)[bones] - truth.joints(canonical=True)[bones], axis=1).max()
    moved = hybrid.limb_move(wrong, hybrid.MIRRORED_ARMS[0], anny_fit.FitOptions(iters=(10, 20, 30)), Deadline())
    assert err(wrong, arm) > 0.3 and err(moved, arm) < 0.02, (err(wrong, arm), err(moved, arm))
    assert err(moved, other) < 0.01, err(moved, other)
