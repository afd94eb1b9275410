"""Single-image LVD on held-out synthetic renders (issue 9): mask IoU of the projected fit, V2V after a
scale and translation alignment, inference time, and how they change with mask noise.

    .venv/bin/python benchmarks/image_eval.py --json benchmarks/results/image.json

Cases: 100 by default, seeds 8000+ (training draws its bodies from seed 0's stream), random phenotype, pose wideness
uniform in [0, 1], facing the camera within the model's yaw range (75 degrees), 128 x 128 masks framed as in training with 8% jitter; each mask also with
segmentation-like errors of strength 0.5 and 1.0 (meshreg.image_render.augment_mask). Each input is
measured as LVD predicts it and after the silhouette snap (meshreg.image_fit); a shading model also
gets the render's shaded image with the mask ("shaded").

The spread between cases is wide (10-400 mm V2V), so the summary gives each median with a bootstrap
90% interval and the share of cases within the targets (IoU >= 0.85, V2V <= 60 mm): on 20 cases
that interval was 41-94 mm, too wide to decide a 60 mm target.
"""
import argparse
import json
import os
import time

import numpy as np
import torch


def align_scale_translation(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """x (V, 3) moved by the scale a and translation t minimising ||a x + t - y||^2."""
    xc, yc = x - x.mean(0), y - y.mean(0)
    a = float((xc * yc).sum() / (xc ** 2).sum())
    return a * xc + y.mean(0)


def describe(values, draws: int = 2000) -> dict:
    """Median, mean and the bootstrap 90% interval of the median (fixed seed) of a list of floats."""
    x = np.asarray(values, np.float64)
    boot = np.median(x[np.random.default_rng(0).integers(0, len(x), (draws, len(x)))], 1)
    lo, hi = np.percentile(boot, [5, 95])
    return {"median": float(np.median(x)), "mean": float(np.mean(x)), "median_90ci": [float(lo), float(hi)]}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--cases", type=int, default=100)
    p.add_argument("--json")
    p.add_argument("--weights", default=None)
    args = p.parse_args()
    from meshreg import body, image_infer, poses
    from meshreg.image_render import augment_mask, framing_camera, render
    from meshreg.metrics import per_vertex_error_mm

    torch.set_num_threads(int(os.environ.get("THREADS", "2")))
    model = image_infer.load_model(args.weights)
    res = model.cfg.res
    faces = body.faces()
    rows = []
    for k in range(args.cases):
        rng = np.random.default_rng(8000 + k)
        ph = rng.uniform(0, 1, (1, 6))
        pose = poses.angles_to_pose(poses.sample_pose_angles(rng, float(rng.uniform(0, 1))), body.bone_labels())
        v = body.pose_bodies(ph, pose)[0].astype(np.float64)
        yaw = rng.uniform(-model.cfg.yaw_range, model.cfg.yaw_range)
        cam = framing_camera(v, (res, res), yaw=yaw, fill=model.cfg.fill, rng=rng, jitter=0.08)
        shot = render(v, faces, cam, rng)
        clean = shot.mask
        gt = cam.to_camera(v)  # metres, camera axes
        inputs = ["mask", "shaded"] if model.cfg.shading else ["mask"]
        for strength in (0.0, 0.5, 1.0):
            mask = augment_mask(clean, np.random.default_rng(100 + k), strength)
            for given in inputs:
                t = time.perf_counter()
                out = image_infer.predict_mask(model, mask, shot.image if given == "shaded" else None, snap=True)
                sec = time.perf_counter() - t
                row = {"seed": 8000 + k, "noise": strength, "input": given, "seconds": sec, **{f"{stage}_seconds": x for stage, x in out["seconds"].items()},
                       "iterations": out["iterations"]}
                for name, x in (("lvd", out["lvd_normalised"]), ("snap", out["normalised"])):
                    pix = image_infer.normalised_to_pixels(x, out["framing"], res)
                    iou, proj = image_infer.mask_iou(pix, x[:, 2], faces, clean)
                    row[f"{name}_iou"] = iou
                    row[f"{name}_iou_input"] = float((proj & mask).sum() / max(1, (proj | mask).sum()))
                    row[f"{name}_v2v_mm"] = float(per_vertex_error_mm(align_scale_translation(x, gt), gt).mean())
                rows.append(row)
                print(8000 + k, strength, given, f"LVD IoU {row['lvd_iou']:.3f} V2V {row['lvd_v2v_mm']:.1f} mm | snapped IoU "
                      f"{row['snap_iou']:.3f} V2V {row['snap_v2v_mm']:.1f} mm | {sec:.2f} s", flush=True)
    summary = {}
    metrics = [m for m in rows[0] if m.endswith(("_iou", "_iou_input", "_v2v_mm", "seconds"))]
    for given in sorted({x["input"] for x in rows}):
        for s in (0.0, 0.5, 1.0):
            r = [x for x in rows if x["noise"] == s and x["input"] == given]
            summary[f"{given} {s}"] = {m: describe([x[m] for x in r]) for m in metrics}
            summary[f"{given} {s}"]["within_targets"] = {
                "iou>=0.85": float(np.mean([x["snap_iou"] >= 0.85 for x in r])),
                "v2v<=60mm": float(np.mean([x["snap_v2v_mm"] <= 60 for x in r]))}
    print(json.dumps(summary, indent=1))
    if args.json:
        from meshreg.io_utils import save_json

        save_json(args.json, {"cases": rows, "summary": summary, "resolution": res})


if __name__ == "__main__":
    main()
