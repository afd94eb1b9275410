"""Held-out single views (structured stances, wide poses; seeds never used): the rest tie off and on."""
import sys, json, time, numpy as np
from meshreg import api
from meshreg.methods import hybrid
from meshreg.synth import SynthOptions, body_case
cases = [(f"{st}_partial", SynthOptions(kind="partial", stance=st, yaw_deg=None, noise_mm=3.0, n_points=40_000), 9600 + i)
         for i, st in enumerate(("tpose", "arms_up", "walking", "sitting", "squat"))]
cases += [(f"wide_partial_{k}", SynthOptions(kind="partial", wideness=0.8, yaw_deg=None, noise_mm=3.0, n_points=40_000), 9700 + k) for k in range(3)]
cases += [(f"depth_everyday_{k}", SynthOptions(kind="partial", wideness=0.35, yaw_deg=None, noise_mm=3.0, n_points=40_000, camera_m=2.5), 9800 + k) for k in range(3)]
rows = []
for name, opts, seed in cases:
    case = body_case(seed, opts)
    for tie in (float(sys.argv[1]),):
        hybrid.SINGLE_VIEW_TIE = tie
        t = time.perf_counter()
        reg = api.register(case.scan, seed=0)
        v2v = float(np.linalg.norm(reg.vertices - case.gt, axis=1).mean() * 1000)
        rows.append(dict(case=name, seed=seed, tie=tie, v2v=round(v2v, 2), s=round(time.perf_counter() - t, 1), kept=reg.info["prealign"].get("limb_repairs")))
        print(rows[-1], flush=True)
json.dump(rows, open(sys.argv[2], "w"), indent=1)
