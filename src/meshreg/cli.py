"""The ``meshreg`` command line: a thin layer over the Python API.

Every user error ends with one line on stderr and exit code 2, and writes nothing.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

UP_CHOICES = ("auto", "z", "y", "x", "-z", "-y", "-x")  # meshreg.prepare.UP_CHOICES (not imported: --help stays fast)
UNITS = ("m", "cm", "mm", "in")  # meshreg.prepare.UNIT_SCALE's keys
UNITS_HELP = "the scan's length unit (default auto: m, cm or mm from its size; inches only when named)"


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2
        sys.stderr.write(f"meshreg: error: {message}\n")
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="meshreg", description="Fit a template mesh to scans and point clouds.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    r = sub.add_parser("register", help="register a template to one scan")
    r.add_argument("scan")
    r.add_argument("-o", "--out", required=True, help="output mesh (.ply, .obj, .off, .stl, .glb, .npy)")
    r.add_argument("--method", default=None, choices=["nicp", "lvd", "hybrid"],
                   help="nicp (classical), lvd (learned), hybrid (lvd then nicp; the default with the anny template)")
    r.add_argument("--template", default="anny", help="'anny' (default), 'anny-hand' (Anny's right hand) or a mesh file in the scan's units and frame")
    r.add_argument("--landmarks", help='JSON list of {"vertex": i, "point": [x, y, z]} in the scan\'s units and frame')
    r.add_argument("--report", help="JSON report: timings per stage, settings, pre-alignment")
    r.add_argument("--png", help="picture of the fit coloured by confidence")
    r.add_argument("--html", help="offline 3D report: scan, fit coloured by confidence, correspondence lines")
    r.add_argument("--units", default="auto", choices=("auto",) + UNITS, help=UNITS_HELP)
    r.add_argument("--up", default="auto", choices=UP_CHOICES, help="the scan's up axis; auto (default): z unless the scan "
                   "is about as long along x or y, then whichever explains it clearly best")
    r.add_argument("--camera-eye", metavar="X,Y,Z", help="a depth camera's view: where the camera stood, in the scan's units and "
                   "frame (a sensor's own frame: 0,0,0; a negative first value as --camera-eye=-1,0,2); without it the camera "
                   "is found from the scan")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--max-seconds", type=float, default=None, help="stop cleanly (exit 2, nothing written) after this wall time")
    r.add_argument("-q", "--quiet", action="store_true", help="no progress bar")

    bt = sub.add_parser("batch", help="register every scan of a folder, on Ray (resumable)")
    bt.add_argument("in_dir")
    bt.add_argument("out_dir", help="gets NAME.ply and NAME.json per scan, summary.csv and summary.json")
    bt.add_argument("--method", default=None, choices=["nicp", "lvd", "hybrid"])
    bt.add_argument("--template", default="anny", help="'anny' (default) or 'anny-hand'")
    bt.add_argument("--workers", type=int, default=2, help="Ray workers (one CPU each); default 2")
    bt.add_argument("--address", default=None, help="an existing Ray cluster (default: a local Ray runtime)")
    bt.add_argument("--units", default="auto", choices=("auto",) + UNITS, help=UNITS_HELP)
    bt.add_argument("--up", default="auto", choices=UP_CHOICES, help="as for register")
    bt.add_argument("--max-seconds", type=float, default=None, help="per scan: a slower scan is recorded as failed")
    bt.add_argument("--html", action="store_true", help="also an offline 3D report NAME.html per scan")
    bt.add_argument("--camera-eye", metavar="X,Y,Z", help="a fixed depth camera's eye, the same for every scan (its frames), as "
                    "for register; a scan it did not take is recorded as failed")
    bt.add_argument("-q", "--quiet", action="store_true")

    f = sub.add_parser("fit", help="fit Anny's pose and phenotype to a registration or a scan")
    f.add_argument("source", help="a registration (a mesh in Anny's topology) or a raw scan (registered first)")
    f.add_argument("-o", "--out", required=True, help="parameters as JSON (re-loadable by 'meshreg repose')")
    f.add_argument("--mesh", help="the fitted body as a mesh, in the input's units and frame")
    f.add_argument("--offsets", action="store_true", help="Anny+D: add smooth per-vertex offsets (clothing, hair)")
    f.add_argument("--method", default=None, choices=["nicp", "lvd", "hybrid"], help="registration method for a raw scan")
    f.add_argument("--png", help="picture of the fitted body coloured by its distance to the input")
    f.add_argument("--units", default="auto", choices=("auto",) + UNITS, help=UNITS_HELP)
    f.add_argument("--up", default="auto", choices=UP_CHOICES, help="as for register (a registration in Anny's topology: auto is z)")
    f.add_argument("--camera-eye", metavar="X,Y,Z", help="a raw scan that is a depth camera's view: where the camera stood, as for register")
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--max-seconds", type=float, default=None, help="stop cleanly (exit 2, nothing written) after this wall time")
    f.add_argument("-q", "--quiet", action="store_true")

    rp = sub.add_parser("repose", help="re-pose a fitted body (meshreg fit's JSON)")
    rp.add_argument("params", help="parameters JSON written by 'meshreg fit'")
    rp.add_argument("--pose", required=True, help="rest, apose (Anny's rest), tpose, or another parameters JSON")
    rp.add_argument("-o", "--out", required=True, help="output mesh (.ply, .obj, .off, .stl, .glb, .npy)")
    rp.add_argument("--no-offsets", action="store_true", help="leave out the Anny+D offsets")

    sd = sub.add_parser("sdf", help="neural signed distance fields (fit points -> mesh)")
    sds = sd.add_subparsers(dest="sdf_command", required=True, parser_class=_Parser)
    sf = sds.add_parser("fit", help="fit a field to points (with normals when the file has them) and extract its mesh")
    sf.add_argument("points", help="a point cloud or mesh file")
    sf.add_argument("-o", "--out", required=True, help="the extracted mesh, in the input's units and frame")
    sf.add_argument("--encoding", default="siren", choices=["siren", "fourier"])
    sf.add_argument("--resolution", type=int, default=128, help="marching-cubes grid size (8-512)")
    sf.add_argument("--steps", type=int, default=800)
    sf.add_argument("--seed", type=int, default=0)
    sf.add_argument("--no-orient", action="store_true", help="without normals: the pure eikonal fit instead of estimating oriented normals first")
    sf.add_argument("-q", "--quiet", action="store_true")
    sp = sds.add_parser("space", help="train a shape space (auto-decoder or PointNet) on a synthetic family; draw its latent interpolation")
    sp.add_argument("out", help="the space, .safetensors (its model card, with the measured accuracy, is written beside it)")
    sp.add_argument("--family", default="ellipsoid", help="ellipsoid, metaballs, bezier, blob2d, blob3d or anny")
    sp.add_argument("--shapes", type=int, default=50)
    sp.add_argument("--encoder", default="autodecoder", choices=["autodecoder", "pointnet"])
    sp.add_argument("--steps", type=int, default=1500)
    sp.add_argument("--held-out", type=int, default=5, help="shapes of another seed reconstructed for the card (0: none)")
    sp.add_argument("--figure", help="latent interpolation PNG")
    sp.add_argument("--max-seconds", type=float, help="stop training after this long")
    sp.add_argument("--seed", type=int, default=0)
    sp.add_argument("-q", "--quiet", action="store_true")
    sb = sds.add_parser("bench", help="ellipsoid and metaball fits and shape spaces against their ground truth")
    sb.add_argument("--quick", action="store_true", help="one seed of each fit and one small space (a few minutes)")
    sb.add_argument("--json", help="write results here")

    from meshreg import garment_cli

    garment_cli.add_parser(sub, _Parser)

    im = sub.add_parser("image", help="the Anny-topology body from one foreground mask (single-image LVD)")
    im.add_argument("input", help="a mask PNG (white person on black), an RGBA cut-out, or a photo with --mask")
    im.add_argument("-o", "--out", required=True, help="output mesh (.ply, .obj, ...; metres, z up, nominal 1.7 m height)")
    im.add_argument("--mask", help="the person's mask for a photo (same size)")
    im.add_argument("--overlay", help="overlay PNG of the projected mesh on the input (default: OUT's name + _overlay.png)")
    im.add_argument("--report", help="JSON report: mask IoU of the projected mesh, confidence, iterations, seconds")
    im.add_argument("--no-snap", action="store_true", help="keep LVD's vertices as predicted (no silhouette snap)")

    s = sub.add_parser("synth", help="make a synthetic scan with ground truth")
    s.add_argument("out_dir")
    s.add_argument("--family", default="body", choices=["body", "ellipsoid", "metaballs"])
    s.add_argument("--kind", default="points", choices=["points", "mesh", "partial", "booth"])
    s.add_argument("--pose", default="rest",
                   help="rest, everyday, wide, a wideness in [0, 1], or a stance: tpose, sitting, squat, arms_up, walking, "
                        "arms_crossed, hands_on_hips, hands_behind_head, kneeling, lunge, bending, knee_up, reach_up")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--points", type=int, default=60_000)
    s.add_argument("--noise-mm", type=float, default=2.0)
    s.add_argument("--yaw", default="0", help="degrees, or 'random'")
    s.add_argument("--offset", type=float, default=0.0, help="random offset of at most this many metres")
    s.add_argument("--units", default="m", choices=UNITS)
    s.add_argument("--floor", action="store_true")
    s.add_argument("--stray", type=int, default=0, help="number of stray points")
    s.add_argument("--landmarks", type=int, default=0, help="write this many noisy landmarks")
    s.add_argument("--no-normals", action="store_true")
    s.add_argument("--mesh-detail", type=int, default=1,
                   help="--kind mesh: midpoint subdivisions of the remeshed body (each x4 the triangles; 3: a dense scanner's mesh)")
    s.add_argument("--camera-m", type=float, default=0.0,
                   help="--kind partial: 0, an orthographic camera; else a pinhole camera (a depth sensor) this many metres away")
    s.add_argument("--format", default=None, help="scan file format (ply, obj, off, stl, xyz, pcd, npy, npz)")

    b = sub.add_parser("bench", help="benchmark against ground truth and trimesh's nricp_amberg")
    b.add_argument("--quick", action="store_true", help="one seed per case (under 10 minutes)")
    b.add_argument("--json", help="write results here")
    b.add_argument("--no-peer", action="store_true", help="skip trimesh's nricp_amberg")
    b.add_argument("--cases", nargs="*", help="only cases whose name starts with these")
    b.add_argument("--method", default="hybrid", choices=["nicp", "lvd", "hybrid"])
    b.add_argument("--plot", help="only plot LVD's convergence (error per iteration, per body part) to this PNG")

    t = sub.add_parser("train", help="train a learned method on synthetic Anny data")
    t.add_argument("model", choices=["lvd", "lvd-hand", "lvd-image", "garment-gcn"])
    t.add_argument("--config", help="JSON of training settings (meshreg.methods.lvd.train.TrainConfig, or "
                                    "meshreg.garment_gcn.GcnTrainConfig for garment-gcn)")
    t.add_argument("--resume", action="store_true", help="continue from the checkpoint in the config's out folder")
    t.add_argument("--export", help="after training, write the model as safetensors + model card here")

    d = sub.add_parser("demo", help="synthetic scan -> registration -> mesh, JSON and PNG")
    d.add_argument("--out", default="demo_out")
    d.add_argument("--seed", type=int, default=7)
    return p


def main(argv=None) -> int:
    from meshreg import cpu
    from meshreg.errors import MeshregError

    args = build_parser().parse_args(argv)
    args.omp_wait_policy = cpu.share_if_busy()  # before torch starts: two busy processes' spinning threads stall each other
    try:
        return {"register": cmd_register, "synth": cmd_synth, "bench": cmd_bench, "demo": cmd_demo,
                "train": cmd_train, "fit": cmd_fit, "repose": cmd_repose, "batch": cmd_batch, "sdf": cmd_sdf, "garment": cmd_garment,
                "image": cmd_image}[args.command](args)
    except MeshregError as exc:
        sys.stderr.write(f"meshreg: error: {exc}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("meshreg: interrupted\n")
        return 130
    except MemoryError:
        sys.stderr.write("meshreg: error: out of memory\n")
        return 2
    except Exception as exc:  # an internal error: one line unless asked for the trace
        if os.environ.get("MESHREG_DEBUG"):
            raise
        sys.stderr.write(f"meshreg: internal error: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''} (set MESHREG_DEBUG=1 for details)\n")
        return 1


def _check_outputs(inputs, outputs):
    """Refuse an output that is an input, or two outputs on one path, before any work."""
    from meshreg.errors import MeshregError

    seen = set()
    for o in outputs:
        if o is None:
            continue
        po = Path(o).resolve()
        for i in inputs:
            if i is not None and Path(i).exists() and po == Path(i).resolve():
                raise MeshregError(f"output {o} is the input file; choose another path")
        if po in seen:
            raise MeshregError(f"two outputs go to {o}")
        seen.add(po)


def _cpu_settings(args) -> dict:
    """For the report: torch's threads and OpenMP's wait policy (:func:`meshreg.cpu.share_if_busy`)."""
    import torch

    return {"torch_threads": torch.get_num_threads(), "omp_wait_policy": getattr(args, "omp_wait_policy", "active")}


def cmd_register(args) -> int:
    from meshreg.api import register
    from meshreg.errors import Deadline, MeshregError
    from meshreg.scan import MESH_FORMATS

    _check_outputs([args.scan, args.landmarks, args.template], [args.out, args.report, args.png, args.html])
    if args.html and Path(args.html).suffix.lower() not in (".html", ".htm"):
        raise MeshregError(f"--html must end in .html; got '{args.html}'")
    ext = Path(args.out).suffix.lower()
    if ext not in MESH_FORMATS + (".npy",):
        raise MeshregError(f"--out must end in one of {', '.join(MESH_FORMATS + ('.npy',))}; got '{ext or '(none)'}'")
    Deadline(args.max_seconds)  # validate before any work
    eye = _camera_eye(args)
    t0 = time.perf_counter()
    reg = register(args.scan, template=args.template, method=args.method, landmarks=args.landmarks,
                   units=args.units, up=args.up, progress=not args.quiet, seed=args.seed,
                   max_seconds=args.max_seconds, camera_eye=eye)
    reg.settings["cpu"] = _cpu_settings(args)
    write_registration(reg, args.out, args.report, args.png, forbid=(args.scan,), html=args.html, scan=args.scan)
    wall = time.perf_counter() - t0
    if not args.quiet:
        print(f"registered {Path(args.scan).name} -> {args.out}: {len(reg.vertices)} vertices, "
              f"mean confidence {reg.confidence.mean():.2f}, {wall:.1f} s")
    warn_if_suspect(reg)
    if not args.quiet:
        note_uncovered(reg)
    return 0


def _camera_eye(args) -> list | None:
    """``--camera-eye`` as [x, y, z], or None where it is not given."""
    return None if args.camera_eye is None else _three_numbers(args.camera_eye, "--camera-eye")


def _three_numbers(text: str, flag: str) -> list:
    """``"x,y,z"`` -> [x, y, z] (finite floats), or a one-line error naming ``flag``."""
    from meshreg.errors import MeshregError

    try:
        values = [float(v) for v in text.replace(" ", ",").split(",") if v]
    except ValueError:
        values = []
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise MeshregError(f"{flag} must be three numbers x,y,z; got '{text}'")
    return values


def note_uncovered(reg) -> None:
    """One line on stderr naming what the scan did not measure (``info['coverage']``), where it missed some of the fit."""
    from meshreg.coverage import note

    line = note(reg.info.get("coverage", {}), reg.info.get("fit_quality", {}).get("single_view", False))
    if line:
        print(line, file=sys.stderr)


def warn_if_suspect(reg) -> None:
    """One line on stderr when the fit explains the scan poorly (``info['fit_quality']``)."""
    q = reg.info.get("fit_quality", {})
    if q.get("suspect"):
        body = f", its body {q['body_score_mm']:.0f} mm before NICP" if "body_score_mm" in q else ""
        from meshreg.api import SUSPECT_RELATIVE, SUSPECT_RELATIVE_VIEW, SUSPECT_UNEXPLAINED, UNEXPLAINED_M

        limit = f"a single view is flagged above {SUSPECT_RELATIVE_VIEW:g}x" if q.get("single_view") else \
            f"good fits score up to ~1.0x, flagged above {SUSPECT_RELATIVE:g}x"
        share = q.get("unexplained_share", 0.0)
        beyond = q.get("unexplained_beyond_mm", 1000.0 * UNEXPLAINED_M) / 10.0
        far = f"; {100 * share:.1f}% of its points lie over {beyond:.3g} cm from the fit, flagged above" \
              f" {100 * SUSPECT_UNEXPLAINED:g}%" if share > SUSPECT_UNEXPLAINED else ""
        print(f"warning: the fit explains the scan poorly (fit score {q['fit_score_mm']:.1f} mm{body}, {q['relative_score']:.2f}x a"
              f" perfect fit's {q['perfect_fit_mm']:.1f} mm on this scan; {limit}{far}):"
              " the pose is probably wrong in places; check the overlay (--png/--html)", file=sys.stderr)


def _mesh_out(path):
    from meshreg.errors import MeshregError
    from meshreg.scan import MESH_FORMATS

    if path is not None and Path(path).suffix.lower() not in MESH_FORMATS + (".npy",):
        raise MeshregError(f"mesh output must end in one of {', '.join(MESH_FORMATS + ('.npy',))}; got '{Path(path).suffix or '(none)'}'")


def _write_mesh(path, vertices, faces, forbid):
    from meshreg.io_utils import save_npy
    from meshreg.scan import save_scan

    if Path(path).suffix.lower() == ".npy":
        save_npy(path, vertices, forbid)
    else:
        save_scan(path, vertices, faces=faces, forbid=forbid)


def cmd_garment(args) -> int:
    from meshreg import garment_cli

    return garment_cli.run(args, _check_outputs)


def cmd_sdf(args) -> int:
    return {"fit": _sdf_fit, "space": _sdf_space, "bench": _sdf_bench}[args.sdf_command](args)


def _sdf_space(args) -> int:
    from meshreg.errors import MeshregError
    from meshreg.sdf_bench import train_family_space
    from meshreg.sdf_space import interpolation_figure, save_space
    from meshreg.shape_families import FAMILIES
    from meshreg.weights import card_path

    if args.family not in FAMILIES:
        raise MeshregError(f"unknown family '{args.family}'; choose one of {', '.join(FAMILIES)}")
    if not Path(args.out).name.endswith(".safetensors"):
        raise MeshregError("the space must be written as .safetensors")
    if args.figure and Path(args.figure).suffix.lower() != ".png":
        raise MeshregError("--figure must end in .png")
    if not 2 <= args.shapes <= 2000 or args.steps < 1 or args.held_out < 0:
        raise MeshregError("--shapes must be in [2, 2000], --steps at least 1 and --held-out at least 0")
    _check_outputs([], [args.out, str(card_path(args.out))] + ([args.figure] if args.figure else []))
    space, report = train_family_space(args.family, args.shapes, args.encoder, args.steps, args.seed, args.held_out,
                                       progress=not args.quiet, max_seconds=args.max_seconds)
    save_space(space, args.out, {"measured": report})
    if args.figure:
        interpolation_figure(space, args.figure)
    if not args.quiet:
        held = report.get("held_out_chamfer", {})
        print(f"{args.family} space ({args.encoder}, {args.shapes} shapes) trained in {report['train_seconds']:.0f} s; "
              f"Chamfer % of diagonal: training median {report['train_chamfer']['median_pct']:.2f}"
              + "".join(f", held-out ({m}) median {v['median_pct']:.2f}" for m, v in held.items()) + f" -> {args.out}")
    return 0


def _sdf_bench(args) -> int:
    from meshreg.sdf_bench import run

    if args.json:
        _check_outputs([], [args.json])
    result = run(quick=args.quick, progress=True)
    for r in result["fits"]:
        metric = f"semi-axes error {r['max_axis_error_pct']:.2f}%" if r["shape"] == "ellipsoid" else f"Chamfer {r['chamfer_pct_diag']:.2f}% of diagonal"
        print(f"{r['shape']:<10} {r['encoding']:<8} normals={str(r['normals']):<9} seed {r['seed']}: {metric}, "
              f"normal consistency {r['normal_consistency']:.3f} ({r['seconds']:.1f} s)")
    for s in result["spaces"]:
        held = ", ".join(f"held-out {m} {v['median_pct']:.2f}%" for m, v in s.get("held_out_chamfer", {}).items())
        print(f"space {s['family']} ({s['encoder']}, {s['shapes']} shapes): {s['train_seconds']:.0f} s, training {s['train_chamfer']['median_pct']:.2f}%, {held}")
    print("targets:", ", ".join(f"{k} {'met' if v else 'NOT met'}" for k, v in result["targets"].items()))
    if args.json:
        from meshreg.io_utils import save_json

        save_json(args.json, result)
    return 0


def _sdf_fit(args) -> int:
    from meshreg import geometry, sdf
    from meshreg.errors import MeshregError
    from meshreg.scan import MESH_FORMATS, load_scan, save_scan

    _check_outputs([args.points], [args.out])
    if Path(args.out).suffix.lower() not in MESH_FORMATS:
        raise MeshregError(f"-o must end in one of {', '.join(MESH_FORMATS)}; got '{Path(args.out).suffix or '(none)'}'")
    if not 8 <= args.resolution <= 512:
        raise MeshregError(f"--resolution must be in [8, 512]; got {args.resolution}")
    if args.steps < 1:
        raise MeshregError("--steps must be at least 1")
    scan = load_scan(args.points)
    pts, nrm = scan.points, scan.normals
    if scan.is_mesh:  # a mesh: points and normals from its surface
        pts, fid, _ = geometry.sample_surface(scan.points, scan.faces, 20_000, np.random.default_rng(args.seed))
        nrm = geometry.face_normals(scan.points, scan.faces)[fid]
    t = time.perf_counter()
    field = sdf.fit_sdf(pts, nrm, sdf.SdfOptions(encoding=args.encoding, steps=args.steps, seed=args.seed, orient=not args.no_orient), progress=not args.quiet)
    v, f = sdf.extract_mesh(field, args.resolution)
    save_scan(args.out, v, faces=f, forbid=(args.points,))
    if not args.quiet:
        how = "with normals" if nrm is not None else "without normals" if args.no_orient else "with estimated normals"
        print(f"fitted {args.encoding} ({how}) to {len(pts)} points in "
              f"{time.perf_counter() - t:.1f} s -> {args.out}: {len(v)} vertices")
    return 0


def cmd_batch(args) -> int:
    from meshreg.batch import run_batch
    from meshreg.errors import Deadline, MeshregError

    if args.template not in ("anny", "anny-hand"):
        raise MeshregError("--template must be 'anny' or 'anny-hand' in a batch")
    Deadline(args.max_seconds)
    eye = _camera_eye(args)
    s = run_batch(args.in_dir, args.out_dir, method=args.method, template=args.template, workers=args.workers,
                  address=args.address, units=args.units, up=args.up, max_seconds=args.max_seconds, progress=not args.quiet,
                  html=args.html, camera_eye=eye)
    print(f"{s['scans']} scans: {s['attempted_now']} attempted now, {s['skipped_done']} already done, "
          f"{s['failed']} failed; {s['wall_seconds']:.1f} s; summary in {args.out_dir}/summary.csv")
    return 0


def cmd_fit(args) -> int:
    from meshreg import body
    from meshreg.anny_params import save_params
    from meshreg.errors import Deadline, MeshregError
    from meshreg.fitting import fit
    from meshreg.io_utils import all_or_nothing

    _check_outputs([args.source], [args.out, args.mesh, args.png])
    if Path(args.out).suffix.lower() != ".json":
        raise MeshregError(f"-o must be a .json file; got '{args.out}'")
    _mesh_out(args.mesh)
    Deadline(args.max_seconds)
    eye = _camera_eye(args)
    t0 = time.perf_counter()
    params = fit(args.source, offsets=args.offsets, units=args.units, up=args.up, method=args.method, seed=args.seed,
                 max_seconds=args.max_seconds, progress=not args.quiet, camera_eye=eye)
    verts = params.vertices()
    with all_or_nothing():  # the parameters, mesh and picture together, or none of them
        if args.mesh:
            _write_mesh(args.mesh, verts, body.faces(), (args.source,))
        if args.png:
            from meshreg.prepare import up_rotation
            from meshreg.render import render_views

            d = params.info["distance_to_input_mm"]
            render_views(args.png, verts @ up_rotation(params.frame["up"]).T, body.faces(), params.residual_mm, vmax=30.0,
                         label="distance to input (mm)", title=f"meshreg fit: mean {d['mean']:.1f} mm", forbid=(args.source,))
        save_params(params, args.out)
    if not args.quiet:
        m = params.info["measurements"]
        print(f"fitted {Path(args.source).name} -> {args.out}: mean distance {params.info['distance_to_input_mm']['mean']:.1f} mm, "
              f"height {m['height_m']:.3f} m, {time.perf_counter() - t0:.1f} s")
    return 0


def cmd_repose(args) -> int:
    from meshreg import body
    from meshreg.anny_params import NAMED_POSES, load_params
    from meshreg.fitting import repose

    pose_file = None if args.pose in NAMED_POSES else args.pose
    _check_outputs([args.params, pose_file], [args.out])
    _mesh_out(args.out)
    params = load_params(args.params)
    pose = args.pose if pose_file is None else load_params(pose_file)
    verts = repose(params, pose, with_offsets=not args.no_offsets)
    _write_mesh(args.out, verts, body.faces(), (args.params,))
    print(f"re-posed {Path(args.params).name} to {args.pose} -> {args.out}")
    return 0


def write_registration(reg, out, report=None, png=None, forbid=(), html=None, scan=None, values=None, label=None, vmax=None):
    """The registration's mesh (or .npy), and on request its JSON report, PNG and HTML report.
    html needs ``scan`` (a path or a Scan); ``values`` (V,) default 1 - confidence."""
    from meshreg.io_utils import all_or_nothing, save_json

    with all_or_nothing():  # all of them or, if one fails, none
        _write_mesh(out, reg.vertices, reg.faces, forbid)
        if report:
            save_json(report, reg.report(), forbid)
        if png:
            from meshreg.render import render_views

            render_views(png, _z_up(reg), reg.faces, 1.0 - reg.confidence, label="1 - confidence", vmax=1.0, forbid=forbid)
        if html:
            from meshreg.prepare import up_rotation
            from meshreg.report_html import write_html
            from meshreg.scan import Scan, load_scan

            sc = scan if isinstance(scan, Scan) else load_scan(scan)
            up = up_rotation(reg.info.get("up", "z"))
            vals = 1.0 - reg.confidence if values is None else values
            write_html(html, sc.points @ up.T, _z_up(reg), reg.faces, vals, label or "1 - confidence",
                       vmax=1.0 if values is None else vmax, correspondences=reg.correspondences,
                       title=_html_title(reg), forbid=forbid)


def _html_title(reg) -> str:
    """The HTML report's title: the method and, where measured, the fit's quality (``info['fit_quality']``)."""
    q = reg.info.get("fit_quality", {})
    title = f"meshreg {reg.method}"
    if "relative_score" in q:
        title += f" - fit score {q['fit_score_mm']:.1f} mm, {q['relative_score']:.2f}x a perfect fit's"
    elif "fit_score_mm" in q:
        title += f" - fit score {q['fit_score_mm']:.1f} mm"
    return title + (" - SUSPECT: the pose is probably wrong in places" if q.get("suspect") else "")


def _z_up(reg):
    from meshreg.prepare import up_rotation

    return reg.vertices @ up_rotation(reg.info.get("up", "z")).T


def _pose_option(text: str) -> tuple[float, str]:
    """``--pose`` of ``synth``: (the sampler's wideness, a stance of poses.STANCES or '')."""
    from meshreg.errors import MeshregError
    from meshreg.poses import STANCES

    named = {"rest": 0.0, "everyday": 0.35, "wide": 0.8}
    if text in named:
        return named[text], ""
    if text in STANCES:
        return 0.0, text
    try:
        w = float(text)
    except ValueError:
        raise MeshregError(f"--pose must be rest, everyday, wide, a number in [0, 1] or one of {', '.join(STANCES)}; got '{text}'") from None
    if not 0.0 <= w <= 1.0:
        raise MeshregError(f"--pose wideness must be in [0, 1]; got {w}")
    return w, ""


def cmd_synth(args) -> int:
    from meshreg import synth
    from meshreg.errors import MeshregError
    from meshreg.scan import Scan, save_scan

    yaw = None if args.yaw == "random" else _float(args.yaw, "--yaw")
    if args.points < 100:
        raise MeshregError(f"--points must be at least 100; got {args.points}")
    for flag, value in (("--stray", args.stray), ("--landmarks", args.landmarks), ("--noise-mm", args.noise_mm), ("--offset", args.offset)):
        if not value >= 0:  # also NaN
            raise MeshregError(f"{flag} must be at least 0; got {value}")
    if not 0 <= args.mesh_detail <= 4:
        raise MeshregError(f"--mesh-detail must be 0 to 4 (4: ~2M triangles); got {args.mesh_detail}")
    if not (args.camera_m == 0 or 0.5 <= args.camera_m <= 100):  # also NaN
        raise MeshregError(f"--camera-m must be 0 (orthographic) or 0.5 to 100 metres; got {args.camera_m}")
    if args.camera_m and args.kind != "partial":
        raise MeshregError(f"--camera-m is for --kind partial (one view); got --kind {args.kind}")
    fmt = args.format or ("ply" if args.kind != "mesh" else "obj")
    if args.kind == "mesh" and fmt in ("xyz", "npy", "txt", "pcd"):
        raise MeshregError(f"--format {fmt} cannot hold a mesh; use ply, obj, off, stl or npz")
    if args.family == "body":
        wideness, stance = _pose_option(args.pose)
        opts = synth.SynthOptions(kind=args.kind, n_points=args.points, wideness=wideness, stance=stance,
                                  noise_mm=args.noise_mm, yaw_deg=yaw, offset_m=args.offset, floor=args.floor,
                                  stray=args.stray, units=args.units, normals=not args.no_normals, n_landmarks=args.landmarks,
                                  mesh_detail=args.mesh_detail, camera_m=args.camera_m)
        case = synth.body_case(args.seed, opts)
    elif args.family == "ellipsoid":
        case = synth.ellipsoid_case(args.seed, n_points=args.points)
        tv, tf = synth.ellipsoid()
        save_scan(Path(args.out_dir) / "template.obj", tv, faces=tf)
    else:
        v, f = synth.metaballs(args.seed)
        case = synth.SynthCase(f"metaballs_{args.seed}", Scan(points=v, faces=f), v, {"seed": args.seed})
        fmt = args.format or "obj"
    paths = synth.write_case(case, args.out_dir, fmt)
    print(json.dumps(paths))
    return 0


def _float(text, name):
    from meshreg.errors import MeshregError

    try:
        return float(text)
    except ValueError:
        raise MeshregError(f"{name} must be a number or 'random'; got '{text}'") from None


def cmd_bench(args) -> int:
    from meshreg.bench import format_table, run_bench
    from meshreg.io_utils import save_json

    if args.plot:
        from meshreg.bench import lvd_convergence, plot_convergence

        conv = lvd_convergence(args.quick, args.cases)
        plot_convergence(conv, args.plot)
        if args.json:
            save_json(args.json, conv)
        print(f"LVD V2V by iteration (mm): " + " ".join(f"{v:.0f}" for v in conv["overall"]) + f"; wrote {args.plot}")
        return 0
    result = run_bench(quick=args.quick, peer=not args.no_peer, cases=args.cases, method=args.method)
    print(format_table(result))
    print(json.dumps(result["summary"]))
    if args.json:
        save_json(args.json, result)
    return 0


def cmd_train(args) -> int:
    if args.model == "garment-gcn":
        return _train_garment_gcn(args)
    from meshreg.methods.lvd.train import TrainConfig, export_weights, train

    cfg = TrainConfig.from_file(args.config) if args.config else TrainConfig()
    if args.model in ("lvd-image", "lvd-hand"):
        cfg.kind = args.model[4:]
        if not args.config:
            cfg.out = f"runs/lvd_{cfg.kind}"
    meta = train(cfg, resume=args.resume)
    print(json.dumps({"steps": meta["step"], "seconds": round(meta["seconds"], 1),
                      "final_loss": meta["losses"][-1][1] if meta["losses"] else None, "out": cfg.out}))
    if args.export:
        card = export_weights(Path(cfg.out) / "checkpoint.safetensors", args.export,
                              {"name": {"image": "lvd_image", "hand": "lvd_hand"}.get(cfg.kind, "lvd_anny")})
        print(f"wrote {args.export} (sha256 {card['sha256'][:12]}...)")
    return 0


def _train_garment_gcn(args) -> int:
    from meshreg.errors import MeshregError
    from meshreg.garment_gcn import GcnTrainConfig, plot_log, save_model, train
    from meshreg.io_utils import save_json

    if args.resume:
        raise MeshregError("--resume is for lvd; the garment GCN trains in minutes from scratch")
    cfg = GcnTrainConfig.from_file(args.config) if args.config else GcnTrainConfig()
    out = Path(cfg.out)
    _check_outputs([args.config], [str(out / "garment_gcn.safetensors"), args.export])
    model, log = train(cfg)
    save_json(out / "log.json", log)
    plot_log(log, out / "losses.png")
    card = save_model(model, out / "garment_gcn.safetensors", log)
    if args.export:
        card = save_model(model, args.export, log)
        print(f"wrote {args.export} (sha256 {card['sha256'][:12]}...)")
    print(json.dumps({"seconds": round(log["seconds"], 1), "validation_mm": card["validation_mm"], "out": str(out)}))
    return 0


def cmd_image(args) -> int:
    from meshreg import body, image_infer
    from meshreg.io_utils import save_json

    overlay = args.overlay or str(Path(args.out).with_name(Path(args.out).stem + "_overlay.png"))
    _check_outputs([args.input, args.mask], [args.out, overlay, args.report])
    _mesh_out(args.out)
    if Path(overlay).suffix.lower() != ".png":
        from meshreg.errors import MeshregError

        raise MeshregError(f"--overlay must be a .png file; got '{overlay}'")
    image, mask = image_infer.read_mask(args.input, args.mask)
    t = time.perf_counter()
    model = image_infer.load_model()
    t_load = time.perf_counter() - t
    t = time.perf_counter()
    out = image_infer.predict_mask(model, mask, image, snap=not args.no_snap)
    seconds = time.perf_counter() - t
    faces = body.faces()
    iou, projected = image_infer.mask_iou(out["pixels"], out["normalised"][:, 2], faces, mask)
    forbid = tuple(p for p in (args.input, args.mask) if p)
    _write_mesh(args.out, out["vertices"], faces, forbid)
    image_infer.write_overlay(overlay, image, projected, mask, forbid)
    if args.report:
        lvd_pix = image_infer.normalised_to_pixels(out["lvd_normalised"], out["framing"], model.cfg.res)
        iou_lvd, _ = image_infer.mask_iou(lvd_pix, out["lvd_normalised"][:, 2], faces, mask)
        save_json(args.report, {"input": str(args.input), "mask_iou": round(iou, 4), "mask_iou_lvd": round(iou_lvd, 4),
                                "snapped": not args.no_snap, "shading_used": out["shading"],
                                "seconds": round(seconds, 3), "stage_seconds": {k: round(v, 3) for k, v in out["seconds"].items()},
                                "model_load_seconds": round(t_load, 3), "iterations": out["iterations"],
                                "mean_confidence": round(float(out["confidence"].mean()), 4),
                                "units": f"metres at a nominal height of {image_infer.NOMINAL_M} m (one image cannot tell the scale)"})
    print(f"{Path(args.input).name} -> {args.out}, {overlay}: mask IoU {iou:.3f}, {out['iterations']} iterations, {seconds:.2f} s")
    return 0


def cmd_demo(args) -> int:
    from meshreg import body, metrics, synth
    from meshreg.api import register
    from meshreg.io_utils import all_or_nothing, save_json
    from meshreg.render import render_views

    out = Path(args.out)
    t0 = time.perf_counter()
    print("building the Anny model (the first run parses its assets, ~1-2 min; later runs < 1 s) ...", flush=True)
    body.anny_model()
    case = synth.body_case(args.seed, synth.SynthOptions(kind="points", n_points=60_000, wideness=0.0))
    paths = synth.write_case(case, out / "scan")
    t = time.perf_counter()
    reg = register(paths["scan"], progress=True, seed=0)
    reg_s = time.perf_counter() - t
    reg.settings["cpu"] = _cpu_settings(args)
    m = metrics.v2v(reg.vertices, case.gt, 1.0, body.vertex_parts(), body.PART_NAMES)
    err = metrics.per_vertex_error_mm(reg.vertices, case.gt)
    with all_or_nothing():
        write_registration(reg, out / "registered.ply", html=out / "report.html", scan=paths["scan"],
                           values=err, label="error (mm)", vmax=30.0)
        save_json(out / "report.json", {**reg.report(), "accuracy": m})
        render_views(out / "registered.png", reg.vertices, reg.faces, err, vmax=30.0,
                     title=f"meshreg {reg.method}: V2V mean {m['v2v_mean_mm']:.1f} mm, {reg_s:.1f} s")
    print(f"V2V mean {m['v2v_mean_mm']:.1f} mm (median {m['v2v_median_mm']:.1f}, p90 {m['v2v_p90_mm']:.1f}); "
          f"register {reg_s:.1f} s; wrote {out}/registered.ply, report.json, registered.png, report.html "
          f"({time.perf_counter() - t0:.0f} s in all)")
    return 0


def entry() -> None:
    """The ``meshreg`` command: :func:`main`, then an exit that skips the interpreter's teardown.

    Tearing down the ~1,500 modules a registration loads (torch's among them) took 0.5-0.7 s of every
    command's wall time after its last output was written (measured on the demo's ``register``: 0.71 s,
    0.04 s with this exit). Every file meshreg writes is closed (and renamed into place) before
    :func:`main` returns; the standard streams are flushed and the ``atexit`` handlers (Ray's shutdown,
    among others) run here. Where another non-daemon thread is still alive, Python's own exit waits
    for it as usual.
    """
    import atexit
    import threading

    def flush():
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except Exception:  # a closed or broken pipe: nothing more can be said on it
                pass

    rc = main()
    flush()
    waiting = [t for t in threading.enumerate() if t is not threading.main_thread() and not t.daemon]
    if waiting or not hasattr(atexit, "_run_exitfuncs"):
        raise SystemExit(rc)
    atexit._run_exitfuncs()
    flush()  # what the handlers printed
    os._exit(rc)


if __name__ == "__main__":
    entry()
