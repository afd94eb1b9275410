"""meshreg batch on Ray: outputs per scan, a failing scan recorded, resume, refusals."""
import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("ray")


def _cli(*args):
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1] / "src")}
    return subprocess.run([sys.executable, "-m", "meshreg.cli", *args], capture_output=True, text=True, env=env)


def test_batch_registers_records_failures_and_resumes(anny, tmp_path):
    from meshreg.scan import save_scan
    from meshreg.synth import SynthOptions, body_case

    scans = tmp_path / "scans"
    gts = {}
    for i in range(2):
        case = body_case(60 + i, SynthOptions(kind="points", n_points=15_000))
        save_scan(scans / f"body{i}.ply", case.scan.points)
        gts[f"body{i}"] = case.gt
    (scans / "broken.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 9\n")
    (scans / "notes.txt.bak").write_text("not a scan")
    before = {p.name: p.read_bytes() for p in scans.iterdir()}
    out = tmp_path / "out"
    r = _cli("batch", str(scans), str(out), "--method", "nicp", "--workers", "2", "--html", "-q")
    assert r.returncode == 0, r.stderr
    assert {p.name: p.read_bytes() for p in scans.iterdir()} == before
    for name, gt in gts.items():
        import trimesh

        v = np.asarray(trimesh.load(out / f"{name}.ply", process=False).vertices)
        assert np.linalg.norm(v - gt, axis=1).mean() * 1000 < 20.0
        assert json.loads((out / f"{name}.json").read_text())["method"] == "nicp"
        assert (out / f"{name}.html").stat().st_size > 100_000
    rows = {r["scan"]: r for r in csv.DictReader(open(out / "summary.csv"))}
    assert set(rows) == {"body0.ply", "body1.ply", "broken.ply"}
    assert rows["broken.ply"]["status"] == "failed" and rows["broken.ply"]["error"]
    assert rows["body0.ply"]["status"] == "ok" and 0 < float(rows["body0.ply"]["fit_score_mm"]) < 15
    assert not (out / "broken.ply").exists()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["failed"] == 1 and summary["attempted_now"] == 3
    # resume: finished scans are skipped, the failed one is tried again
    r = _cli("batch", str(scans), str(out), "--method", "nicp", "--workers", "1", "-q")
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["skipped_done"] == 2 and summary["attempted_now"] == 1 and len(summary["rows"]) == 3


def test_batch_with_a_fixed_cameras_eye(anny, tmp_path):
    """``--camera-eye``: one depth camera's eye for every scan of the folder (its frames); a scan it did not take (a
    full scan) is recorded as failed with its one-line reason, the view is registered."""
    from meshreg.scan import save_scan
    from meshreg.synth import SynthOptions, body_case

    scans = tmp_path / "scans"
    view = body_case(61, SynthOptions(kind="partial", n_points=15_000, camera_m=2.0))
    save_scan(scans / "frame0.ply", view.scan.points)
    save_scan(scans / "whole.ply", body_case(60, SynthOptions(kind="points", n_points=15_000)).scan.points)
    eye = ",".join(f"{v:.4f}" for v in view.meta["camera_eye"])
    out = tmp_path / "out"
    r = _cli("batch", str(scans), str(out), "--method", "nicp", "--workers", "1", "--camera-eye=" + eye, "-q")
    assert r.returncode == 0, r.stderr
    rows = {r["scan"]: r for r in csv.DictReader(open(out / "summary.csv"))}
    assert rows["frame0.ply"]["status"] == "ok", rows["frame0.ply"]
    assert (out / "frame0.ply").exists() and json.loads((out / "frame0.json").read_text())["method"] == "nicp"
    assert rows["whole.ply"]["status"] == "failed" and "did not take this scan" in rows["whole.ply"]["error"], rows["whole.ply"]
    assert not (out / "whole.ply").exists()


@pytest.mark.parametrize("make, extra, message", [
    (lambda d: None, [], "not a folder"),
    (lambda d: d.mkdir(), [], "no scan files"),
    (lambda d: (d.mkdir(), (d / "a.ply").write_text("x")), ["--workers", "0"], "at least 1"),
    (lambda d: (d.mkdir(), (d / "a.ply").write_text("x")), ["--template", "teapot.obj"], "template"),
    (lambda d: (d.mkdir(), (d / "a.ply").write_text("x")), ["--camera-eye", "1,2"], "three numbers"),
])
def test_batch_refusals(tmp_path, make, extra, message):
    d = tmp_path / "in"
    make(d)
    r = _cli("batch", str(d), str(tmp_path / "out"), *extra)
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and message in r.stderr, r.stderr
    assert not (tmp_path / "out").exists()
