"""The learned garment registration (issue 4): the wrap's losses, the warm start, one training
step, the shipped weights, the method end to end and ``meshreg train garment-gcn``."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from meshreg import garment_gcn as GG


@pytest.fixture(scope="module")
def sample():
    return GG.reference_sample()


def test_register_losses_are_zero_where_expected_and_finite_on_a_collapsed_garment(sample):
    cfg = GG.GcnTrainConfig()
    s = sample.x.clone()
    _, terms = GG.register_loss(s.clone(), s, sample, cfg)
    assert float(terms["tangent"]) == 0 and float(terms["smooth"]) == 0 and float(terms["collision"]) == 0  # outside the body
    assert abs(float(terms["tension"]) - 1) < 1e-5  # in mean squared edge lengths
    inside = (0.5 * s).requires_grad_(True)  # shrunk into the body sphere: collides
    assert GG.register_loss(inside, s, sample, cfg)[1]["collision"].item() > 0
    w = torch.zeros_like(s, requires_grad=True)  # every vertex on one point
    total, _ = GG.register_loss(w, s, sample, cfg)
    total.backward()
    assert torch.isfinite(total) and torch.isfinite(w.grad).all()
    st, _ = GG.stretch_loss(w, sample)
    assert torch.isfinite(st)


def test_the_untrained_model_is_closest_point_transfer(sample):
    for stretch in (True, False):
        model = GG.GarmentGCN(GG.GcnTrainConfig(stretch=stretch))
        s, w = model(sample)
        assert torch.equal(s, sample.x) and torch.equal(w, sample.x)  # zero last layers: identity
    cp, _ = sample.closest(sample.x)
    assert np.allclose(GG.predict(model, sample), cp.numpy(), atol=1e-6)


def test_one_training_step_lowers_the_wrap_loss(sample):
    torch.manual_seed(0)
    cfg = GG.GcnTrainConfig(stretch=False)
    model = GG.GarmentGCN(cfg)
    opt = torch.optim.Adam(model.register.parameters(), lr=1e-3)
    losses = []
    for _ in range(3):
        _, w = model(sample)
        loss, _ = GG.register_loss(w, sample.x, sample, cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < losses[0]


def test_shipped_weights_load_and_reproduce_their_recorded_prediction():
    from meshreg.weights import load_card

    model = GG.load_model()
    card = load_card(Path(GG.__file__).parent / "models" / "garment_gcn.safetensors")
    assert np.allclose(GG.reference_prediction(model), np.array(card["check"]["values"]), atol=1e-5)
    assert card["validation_mm"] and card["train_seconds"] > 0


def test_gcn_method_registers_a_held_out_garment():
    from meshreg.garment_reg import correspondence_error_mm, register_garment
    from meshreg.garments import make_garment

    g = make_garment("trousers", 9911)
    gcn = correspondence_error_mm(register_garment(g.vertices, g.faces, g.body_vertices, g.body_faces, "gcn"), g).mean()
    closest = correspondence_error_mm(register_garment(g.vertices, g.faces, g.body_vertices, g.body_faces, "closest"), g).mean()
    assert gcn < 15 and gcn < closest + 2.0


def _cli(*args):
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1] / "src")}
    return subprocess.run([sys.executable, "-m", "meshreg.cli", *args], capture_output=True, text=True, env=env)


def test_cli_train_garment_gcn_writes_weights_card_log_and_plot_and_refuses_bad_configs(tmp_path):
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"out": str(tmp_path / "run"), "garments_per_type": 1, "val_per_type": 0, "stretch_steps": 3,
                               "steps": 5, "hidden": 8}))
    r = _cli("train", "garment-gcn", "--config", str(cfg), "--export", str(tmp_path / "m.safetensors"))
    assert r.returncode == 0, r.stderr
    for name in ("garment_gcn.safetensors", "garment_gcn.card.json", "log.json", "losses.png"):
        assert (tmp_path / "run" / name).exists(), name
    model = GG.load_model(str(tmp_path / "m.safetensors"))
    assert model.cfg.hidden == 8
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"stepz": 3}))
    r = _cli("train", "garment-gcn", "--config", str(bad))
    assert r.returncode == 2 and "unknown training settings stepz" in r.stderr and len(r.stderr.strip().splitlines()) == 1
