"""Hands: synthetic hand poses and scans, the hand LVD's data, its shipped weights, and the hybrid on
the anny-hand template."""
import numpy as np
import pytest
import torch

from meshreg import body, hands


def _fingertips_to_palm(pose):
    """Mean distance (m) of the five fingertips' last-joint vertices to the hand's centre."""
    hand = hands.posed_hands(np.full((1, 6), 0.5), pose)[0]
    idx, _ = body.hand_subset("R")
    dom = body.dominant_bones()[idx]
    labels = body.bone_labels()
    tips = np.isin(dom, [labels.index(f"finger{f}-3.R") for f in range(1, 6)])
    return float(np.linalg.norm(hand[tips] - hand.mean(0), axis=1).mean())


def test_curl_bends_the_fingers_toward_the_palm():
    rng = np.random.default_rng(0)
    open_, fist = hands.hand_pose(np.random.default_rng(1), 0.0), hands.hand_pose(np.random.default_rng(1), 1.0)
    assert _fingertips_to_palm(fist) < 0.8 * _fingertips_to_palm(open_)
    for b, a in hands.curl_axes().items():
        assert np.isclose(np.linalg.norm(a), 1.0), b
    assert hands.hand_pose(rng).shape == hands.hand_pose(rng, 0.5).shape


def test_hand_training_batch():
    from meshreg.methods.lvd.data import HandPool, make_batch
    from meshreg.methods.lvd.model import LvdConfig

    rng = np.random.default_rng(0)
    pool = HandPool(2, rng, batch=2)
    idx, faces = body.hand_subset("R")
    assert pool.bodies.shape == (2, len(idx), 3) and pool.faces.shape == faces.shape
    pts = pool.scan(pool.bodies[0], rng)
    from scipy.spatial import cKDTree

    d, _ = cKDTree(pool.bodies[0]).query(pts)
    assert np.median(d) < 0.004 and d.max() < 0.06  # on the hand, strays within 3 cm of its box
    cfg = LvdConfig(grid=16, extent=0.1)
    grid, q, vid, target = make_batch(pool, cfg, rng, 2, 64)
    assert grid.shape == (2, 3, 16, 16, 16) and q.shape == (2, 64, 3) and int(vid.max()) < len(idx)
    assert (target.norm(dim=-1) <= cfg.clip + 1e-6).all() and torch.isfinite(grid).all()


def test_hand_model_trains_exports_and_loads(tmp_path):
    from meshreg.methods.lvd.infer import load_model
    from meshreg.methods.lvd.train import TrainConfig, export_weights, train

    cfg = TrainConfig(out=str(tmp_path / "run"), kind="hand", steps=2, batch=1, n_query=32, pool=2, ckpt_every=2,
                      model={"grid": 16, "channels": [4, 8], "hidden": 16, "fourier": 2, "extent": 0.1})
    train(cfg, progress=False)
    card = export_weights(tmp_path / "run" / "checkpoint.safetensors", tmp_path / "h.safetensors", {"name": "t"})
    model = load_model(str(tmp_path / "h.safetensors"))
    assert model.rest_enc.shape[0] == len(body.hand_subset("R")[0]) and card["train_config"]["kind"] == "hand"


# ---------------------------------------------------------------- the shipped hand model

def _hand_scan(seed, curl):
    rng = np.random.default_rng(seed)
    hand = hands.posed_hands(rng.uniform(0, 1, (1, 6)), hands.hand_pose(rng, curl))[0]
    pts, nrm = hands.hand_scan(hand, rng, 10_000)
    from meshreg.scan import Scan

    return Scan(points=pts, normals=nrm), hand


def test_shipped_hand_weights_reproduce_the_recorded_prediction():
    from meshreg.methods.lvd.infer import SHIPPED, load_model, reference_prediction, template_rest
    from meshreg.weights import load_card

    card = load_card(SHIPPED["anny-hand"])
    model = load_model(template="anny-hand")
    assert model.rest_enc.shape[0] == 1602
    np.testing.assert_allclose(reference_prediction(model, 16, template_rest("hand")), np.array(card["check"]["values"]), atol=2e-5)


def test_register_a_curled_hand_with_the_default_hybrid():
    """A curled hand (held-out seed): the default for anny-hand is the hybrid, which beats NICP alone
    there (NICP alone assigns fingers wrongly on curled hands: see BENCHMARKS.md)."""
    from meshreg import register

    scan, gt = _hand_scan(9001, 0.7)
    reg = register(scan, template="anny-hand")
    assert reg.method == "hybrid" and reg.vertices.shape == (1602, 3)
    pa = reg.info["prealign"]
    assert pa["hybrid_scores"][pa["hybrid_choice"]] == min(pa["hybrid_scores"].values())
    err = np.linalg.norm(reg.vertices - gt, axis=1).mean()
    assert err < 0.015, err
    lvd = register(scan, template="anny-hand", method="lvd")
    assert lvd.method == "lvd" and np.linalg.norm(lvd.vertices - gt, axis=1).mean() < 0.03
