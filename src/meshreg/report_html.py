"""An offline HTML report of a registration: the scan, the fitted mesh coloured by a per-vertex
value with its legend, optional correspondence lines, orbit controls.

One self-contained file: three.js (r147, MIT, vendored in ``meshreg/viewer/``) and the data
(base64 float32/uint32) are inlined, so it opens from a file path with networking off.
"""
from __future__ import annotations

import base64
import json
from pathlib import Path

import numpy as np

VIEWER = Path(__file__).resolve().parent / "viewer"
MAX_SCAN_POINTS = 30_000
STOPS = ["#30123b", "#4686fb", "#1be5b5", "#a4fc3c", "#fb8022", "#7a0403"]  # turbo-like, low to high


def _b64(a: np.ndarray, dtype) -> str:
    return base64.b64encode(np.ascontiguousarray(a, dtype=dtype).tobytes()).decode("ascii")


def write_html(path, scan_points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, values: np.ndarray | None = None,
               label: str = "value", vmax: float | None = None, correspondences: np.ndarray | None = None,
               title: str = "meshreg", forbid=()) -> None:
    """Write the report. scan_points (N, 3), vertices (V, 3), faces (F, 3) in one frame (z up);
    values (V,) coloured from 0 to ``vmax`` (default their 95th percentile); correspondences (V,)
    index into scan_points (-1: none), drawn as lines on request (every 10th vertex)."""
    from meshreg.io_utils import atomic_path

    rng = np.random.default_rng(0)
    pts = np.asarray(scan_points, np.float64)
    keep = np.sort(rng.choice(len(pts), MAX_SCAN_POINTS, replace=False)) if len(pts) > MAX_SCAN_POINTS else np.arange(len(pts))
    centre = np.asarray(vertices, np.float64).mean(axis=0)
    size = float(np.ptp(vertices, axis=0).max()) or 1.0
    norm = lambda p: (np.asarray(p, np.float64) - centre) / size  # the viewer works in template-size units
    vals = np.zeros(len(vertices)) if values is None else np.nan_to_num(np.asarray(values, np.float64))
    vmax = float(vmax if vmax is not None else (np.quantile(vals, 0.95) if values is not None else 1.0)) or 1.0
    lines = np.zeros((0, 2, 3))
    if correspondences is not None:
        sel = np.flatnonzero(np.asarray(correspondences) >= 0)[::10]
        lines = np.stack([norm(vertices)[sel], norm(pts)[np.asarray(correspondences)[sel]]], axis=1)
    data = {
        "scan": _b64(norm(pts[keep]), np.float32), "verts": _b64(norm(vertices), np.float32),
        "faces": _b64(faces, np.uint32), "values": _b64(np.clip(vals / vmax, 0, 1), np.float32),
        "lines": _b64(lines.reshape(-1, 3), np.float32), "stops": STOPS,
    }
    legend = {"label": label, "vmax": vmax, "has_values": values is not None, "n_scan": int(len(pts)), "n_shown": int(len(keep)),
              "n_vertices": int(len(vertices)), "n_lines": int(len(lines)), "title": title}
    three = (VIEWER / "three.min.js").read_text()
    orbit = (VIEWER / "OrbitControls.js").read_text()
    html = _PAGE.replace("/*THREE*/", three).replace("/*ORBIT*/", orbit).replace("/*DATA*/", json.dumps(data)) \
        .replace("/*LEGEND*/", json.dumps(legend)).replace("{{TITLE}}", _escape(title)) \
        .replace("{{GRADIENT}}", ", ".join(STOPS)).replace("{{LABEL}}", _escape(label)).replace("{{VMAX}}", f"{vmax:.3g}")
    with atomic_path(path, forbid) as tmp:
        Path(tmp).write_text(html, encoding="utf-8")


def _escape(text: str) -> str:
    return str(text).replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


_PAGE = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{{TITLE}}</title>
<style>
 body { margin: 0; font: 13px sans-serif; background: #f4f4f4; overflow: hidden; }
 #panel { position: absolute; top: 8px; left: 8px; background: rgba(255,255,255,.92); padding: 8px 10px; border-radius: 6px; }
 #panel label { display: block; margin: 2px 0; }
 #legend { position: absolute; bottom: 12px; left: 8px; background: rgba(255,255,255,.92); padding: 6px 10px; border-radius: 6px; }
 #bar { width: 220px; height: 12px; background: linear-gradient(to right, {{GRADIENT}}); }
 #ticks { display: flex; justify-content: space-between; width: 220px; }
 canvas { display: block; }
</style></head>
<body>
<div id="panel"><b>{{TITLE}}</b>
 <label><input type="checkbox" id="show-mesh" checked> registered mesh</label>
 <label><input type="checkbox" id="show-scan" checked> scan points</label>
 <label><input type="checkbox" id="show-lines"> correspondence lines</label>
 <label><input type="checkbox" id="show-colour" checked> colour by {{LABEL}}</label>
</div>
<div id="legend"><div>{{LABEL}}</div><div id="bar"></div><div id="ticks"><span>0</span><span>{{VMAX}}</span></div></div>
<script>/*THREE*/</script>
<script>/*ORBIT*/</script>
<script>
const DATA = /*DATA*/;
const LEGEND = /*LEGEND*/;
function f32(s) { const b = atob(s); const u = new Uint8Array(b.length); for (let i = 0; i < b.length; i++) u[i] = b.charCodeAt(i); return new Float32Array(u.buffer); }
function u32(s) { const b = atob(s); const u = new Uint8Array(b.length); for (let i = 0; i < b.length; i++) u[i] = b.charCodeAt(i); return new Uint32Array(u.buffer); }
const stops = DATA.stops.map(c => new THREE.Color(c));
function colour(t) { const x = Math.min(Math.max(t, 0), 1) * (stops.length - 1); const i = Math.min(Math.floor(x), stops.length - 2);
  return stops[i].clone().lerp(stops[i + 1], x - i); }
const renderer = new THREE.WebGLRenderer({antialias: true, preserveDrawingBuffer: true});
renderer.setPixelRatio(window.devicePixelRatio); renderer.setSize(window.innerWidth, window.innerHeight);
renderer.setClearColor(0xf4f4f4); document.body.appendChild(renderer.domElement);
const scene = new THREE.Scene();
const camera = new THREE.PerspectiveCamera(35, window.innerWidth / window.innerHeight, 0.01, 100);
camera.up.set(0, 0, 1); camera.position.set(0, -3.2, 0.3);
const controls = new THREE.OrbitControls(camera, renderer.domElement); controls.target.set(0, 0, 0); controls.update();
scene.add(new THREE.HemisphereLight(0xffffff, 0x444444, 0.9));
const sun = new THREE.DirectionalLight(0xffffff, 0.6); sun.position.set(1, -2, 3); scene.add(sun);
const verts = f32(DATA.verts), faces = u32(DATA.faces), values = f32(DATA.values);
const geo = new THREE.BufferGeometry();
geo.setAttribute("position", new THREE.BufferAttribute(verts, 3)); geo.setIndex(new THREE.BufferAttribute(faces, 1));
geo.computeVertexNormals();
const heat = new Float32Array(verts.length), grey = new Float32Array(verts.length).fill(0.75);
for (let i = 0; i < values.length; i++) { const c = colour(values[i]); heat[3 * i] = c.r; heat[3 * i + 1] = c.g; heat[3 * i + 2] = c.b; }
geo.setAttribute("color", new THREE.BufferAttribute(LEGEND.has_values ? heat : grey, 3));
const mesh = new THREE.Mesh(geo, new THREE.MeshLambertMaterial({vertexColors: true, side: THREE.DoubleSide}));
scene.add(mesh);
const sgeo = new THREE.BufferGeometry(); sgeo.setAttribute("position", new THREE.BufferAttribute(f32(DATA.scan), 3));
const scan = new THREE.Points(sgeo, new THREE.PointsMaterial({color: 0x222222, size: 0.004}));
scene.add(scan);
const lgeo = new THREE.BufferGeometry(); lgeo.setAttribute("position", new THREE.BufferAttribute(f32(DATA.lines), 3));
const lines = new THREE.LineSegments(lgeo, new THREE.LineBasicMaterial({color: 0xd03030}));
lines.visible = false; scene.add(lines);
const on = (id, f) => document.getElementById(id).addEventListener("change", e => { f(e.target.checked); render(); });
on("show-mesh", v => mesh.visible = v);
on("show-scan", v => scan.visible = v);
on("show-lines", v => lines.visible = v);
on("show-colour", v => { geo.setAttribute("color", new THREE.BufferAttribute(v && LEGEND.has_values ? heat : grey, 3)); });
if (!LEGEND.has_values) { document.getElementById("legend").style.display = "none"; document.getElementById("show-colour").disabled = true; }
if (LEGEND.n_lines === 0) document.getElementById("show-lines").disabled = true;
function render() { renderer.render(scene, camera); }
controls.addEventListener("change", render);
window.addEventListener("resize", () => { camera.aspect = window.innerWidth / window.innerHeight; camera.updateProjectionMatrix();
  renderer.setSize(window.innerWidth, window.innerHeight); render(); });
render();
window.MESHREG_READY = true;
</script></body></html>
"""
