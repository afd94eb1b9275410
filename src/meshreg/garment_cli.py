"""``meshreg garment ...``: synth, register, repose, bench (issue 4). A thin layer over
meshreg.garments, meshreg.garment_reg and meshreg.garment_bench.

The body must be in Anny's topology (a ``meshreg register`` result, or an Anny mesh): its
skinning weights are Anny's. Garment and body share one frame and units (auto: from the body's
size); outputs come back in them.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def add_parser(sub, parser_class) -> None:
    from meshreg.cli import UNITS

    g = sub.add_parser("garment", help="garments: register to a body, transfer skinning, re-pose; synthetic garments; bench")
    gs = g.add_subparsers(dest="garment_command", required=True, parser_class=parser_class)
    s = gs.add_parser("synth", help="a synthetic garment on a random Anny body, with ground truth")
    s.add_argument("out_dir")
    s.add_argument("--type", default="tshirt", help="tshirt, trousers, dress or jumpsuit")
    s.add_argument("--seed", type=int, default=0)
    r = gs.add_parser("register", help="register each garment vertex to the body; transfer Anny's skinning weights")
    r.add_argument("garment", help="garment mesh")
    r.add_argument("body", help="body mesh in Anny's topology (e.g. a meshreg register result), same frame and units")
    r.add_argument("-o", "--out", required=True, help="the registration, .npz (read by 'meshreg garment repose')")
    r.add_argument("--method", default="gcn", help="gcn (the default: the shipped graph network), closest or nicp")
    r.add_argument("--units", default="auto", choices=("auto",) + UNITS)
    r.add_argument("--registered", help="also write the garment moved onto its body points (a mesh)")
    p = gs.add_parser("repose", help="re-pose a registered garment with its body")
    p.add_argument("registration", help=".npz written by 'meshreg garment register'")
    p.add_argument("--pose", required=True, help="rest, apose, tpose, or a parameters JSON of 'meshreg fit'")
    p.add_argument("-o", "--out", required=True, help="output folder: garment.ply and body.ply, in the input's units")
    b = gs.add_parser("bench", help="held-out synthetic garments: correspondence error per type and method, penetration")
    b.add_argument("--quick", action="store_true", help="2 garments per type instead of 5")
    b.add_argument("--json", help="write results here")


def run(args, check_outputs) -> int:
    return {"synth": _synth, "register": _register, "repose": _repose, "bench": _bench}[args.garment_command](args, check_outputs)


def _synth(args, check_outputs) -> int:
    from meshreg.errors import MeshregError
    from meshreg.garments import TYPES, make_garment
    from meshreg.io_utils import save_json, save_npy
    from meshreg.scan import save_scan

    if args.type not in TYPES:
        raise MeshregError(f"unknown garment type '{args.type}'; choose one of {', '.join(TYPES)}")
    g = make_garment(args.type, args.seed)
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    save_scan(out / "garment.ply", g.vertices, faces=g.faces)
    save_scan(out / "body.ply", g.body_vertices, faces=g.body_faces)
    save_npy(out / "gt.npy", g.gt)
    save_json(out / "meta.json", {**g.meta, "gt": "gt.npy: (G, 3) each garment vertex's true body point, metres"})
    print(json.dumps({k: str(out / k) for k in ("garment.ply", "body.ply", "gt.npy", "meta.json")}))
    return 0


def _load_body_and_garment(args):
    from meshreg import body, prepare
    from meshreg.errors import MeshregError
    from meshreg.scan import load_scan

    garment, b = load_scan(args.garment), load_scan(args.body)
    if not garment.is_mesh:
        raise MeshregError(f"{args.garment}: the garment must be a mesh with faces")
    faces = body.faces()
    if not b.is_mesh or b.faces.shape != faces.shape or not np.array_equal(b.faces, faces):
        raise MeshregError(f"{args.body}: the body must be a mesh in Anny's topology (register the body scan first: meshreg register)")
    frame = prepare.make_frame(b, args.units, "z")
    return garment, b, frame


def _register(args, check_outputs) -> int:
    from meshreg.errors import MeshregError
    from meshreg.fitting import fit
    from meshreg.garment_reg import METHODS, register_garment
    from meshreg.io_utils import atomic_path
    from meshreg.scan import MESH_FORMATS, Scan, save_scan

    check_outputs([args.garment, args.body], [args.out, args.registered])
    if Path(args.out).suffix.lower() != ".npz":
        raise MeshregError("-o must end in .npz")
    if args.method not in METHODS:
        raise MeshregError(f"unknown garment method '{args.method}'; choose one of {', '.join(METHODS)}")
    if args.registered and Path(args.registered).suffix.lower() not in MESH_FORMATS:
        raise MeshregError(f"--registered must end in one of {', '.join(MESH_FORMATS)}")
    garment, b, frame = _load_body_and_garment(args)
    gv, bv = frame.to_canonical(garment.points), frame.to_canonical(b.points)
    reg = register_garment(gv, garment.faces, bv, b.faces, args.method)
    params = fit(Scan(points=bv, faces=b.faces), units="m")  # the body's pose, for re-posing
    with atomic_path(args.out, (args.garment, args.body)) as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, garment_vertices=gv, garment_faces=garment.faces, face_ids=reg.face_ids, bary=reg.bary,
                                points=reg.points, weights=reg.weights.astype(np.float32), scale=frame.scale,
                                rotation=frame.rotation, units=frame.units, params=json.dumps(params.to_dict()), method=args.method)
    if args.registered:
        save_scan(args.registered, frame.to_scan(reg.points), faces=garment.faces, forbid=(args.garment, args.body))
    d = np.linalg.norm(gv - reg.points, axis=1) * 1000
    print(f"registered {len(gv)} garment vertices ({args.method}) in {reg.seconds:.1f} s; garment-to-body distance "
          f"median {np.median(d):.1f} mm, max {d.max():.1f} mm -> {args.out}")
    return 0


def _repose(args, check_outputs) -> int:
    from meshreg.anny_params import AnnyParams, load_params
    from meshreg.errors import MeshregError
    from meshreg.garment_reg import GarmentRegistration, repose_garment
    from meshreg.prepare import Frame
    from meshreg.scan import save_scan

    try:
        z = np.load(args.registration, allow_pickle=False)
        data = {k: z[k] for k in z.files}
        params = AnnyParams.from_dict(json.loads(str(data["params"])))
        frame = Frame(float(data["scale"]), np.asarray(data["rotation"], np.float64), str(data["units"]), "z")
        reg = GarmentRegistration(str(data["method"]), data["face_ids"], data["bary"], data["points"], data["weights"].astype(np.float64), 0.0)
        gv, gf = data["garment_vertices"], data["garment_faces"]
    except (OSError, KeyError, ValueError, TypeError) as exc:
        raise MeshregError(f"{args.registration}: not a garment registration written by 'meshreg garment register' ({type(exc).__name__})") from None
    target = params.reposed(args.pose if args.pose in ("rest", "apose", "tpose") else load_params(args.pose))
    out = Path(args.out)
    check_outputs([args.registration, args.pose], [str(out / "garment.ply"), str(out / "body.ply")])
    posed = repose_garment(gv, reg, params, target)
    out.mkdir(parents=True, exist_ok=True)
    save_scan(out / "garment.ply", frame.to_scan(posed), faces=gf, forbid=(args.registration,))
    from meshreg import body

    save_scan(out / "body.ply", frame.to_scan(target.vertices(canonical=True)), faces=body.faces(), forbid=(args.registration,))
    print(f"re-posed {len(gv)} garment vertices to '{Path(args.pose).name}' -> {out}/garment.ply, {out}/body.ply")
    return 0


def _bench(args, check_outputs) -> int:
    from meshreg.garment_bench import run

    if args.json:
        check_outputs([], [args.json])
    result = run(quick=args.quick, progress=True)
    print(f"{'type':<10} {'gcn mm':>8} {'closest mm':>11} {'nicp mm':>9} {'penetration':>12}")
    for kind, r in result["types"].items():
        print(f"{kind:<10} {r['gcn_mm']:>8.1f} {r['closest_point_mm']:>11.1f} {r['nicp_mm']:>9.1f} {r['penetration']:>12.4f}")
    if args.json:
        from meshreg.io_utils import save_json

        save_json(args.json, result)
    return 0
