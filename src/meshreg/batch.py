"""Batch registration of a folder of scans on Ray: ``meshreg batch IN_DIR OUT_DIR``.

Each Ray worker is an actor that loads the template and the LVD model once and registers the
scans it is given. Finished scans (their mesh and report exist) are skipped, so a stopped batch
resumes where it stopped; a failing scan is recorded with its one-line error and the batch goes on.
OUT_DIR gets ``NAME.ply`` and ``NAME.json`` per scan (and ``NAME.html`` with ``html``), plus
``summary.csv`` and ``summary.json``.
"""
from __future__ import annotations

import csv
import json
import time
from pathlib import Path

from meshreg.errors import MeshregError
from meshreg.scan import SUPPORTED

SUMMARY_FIELDS = ("scan", "status", "seconds", "mean_confidence", "fit_score_mm", "relative_score", "suspect", "covered_share", "method", "error")


def find_scans(in_dir) -> list[Path]:
    """The scan files directly in ``in_dir`` (sorted), by extension."""
    d = Path(in_dir)
    if not d.is_dir():
        raise MeshregError(f"{in_dir}: not a folder")
    scans = sorted(p for p in d.iterdir() if p.is_file() and p.suffix.lower() in SUPPORTED)
    if not scans:
        raise MeshregError(f"{in_dir}: no scan files ({', '.join(sorted(SUPPORTED))})")
    return scans


def outputs_for(scan: Path, out_dir: Path) -> tuple[Path, Path]:
    return out_dir / f"{scan.stem}.ply", out_dir / f"{scan.stem}.json"


class Worker:
    """Registers scans one at a time; the template and model are loaded once, in the constructor."""

    def __init__(self, method, template, units, up, max_seconds, threads: int = 1, html: bool = False, camera_eye=None):
        import torch

        torch.set_num_threads(threads)
        from meshreg.template import load_template

        self.template = load_template(template) if template in ("anny", "anny-hand") else template
        if method in (None, "lvd", "hybrid") and template == "anny":
            from meshreg.methods.lvd.infer import load_model

            load_model()
        self.args = (method, units, up, max_seconds)
        self.html, self.camera_eye = html, camera_eye

    def register(self, scan: str, out_mesh: str, out_report: str) -> dict:
        from meshreg.api import register
        from meshreg.cli import write_registration

        method, units, up, max_seconds = self.args
        t = time.perf_counter()
        try:
            reg = register(scan, template=self.template, method=method, units=units, up=up, max_seconds=max_seconds,
                           camera_eye=self.camera_eye)
            html = str(Path(out_mesh).with_suffix(".html")) if self.html else None
            write_registration(reg, out_mesh, out_report, forbid=(scan,), html=html, scan=scan)
            q = reg.info.get("fit_quality", {})
            return {"scan": Path(scan).name, "status": "ok", "seconds": round(time.perf_counter() - t, 3),
                    "mean_confidence": round(float(reg.confidence.mean()), 4), "fit_score_mm": q.get("fit_score_mm", ""),
                    "relative_score": q.get("relative_score", ""), "suspect": q.get("suspect", ""),
                    "covered_share": reg.info.get("coverage", {}).get("covered_share", ""), "method": reg.method, "error": ""}
        except MeshregError as exc:
            return {"scan": Path(scan).name, "status": "failed", "seconds": round(time.perf_counter() - t, 3),
                    "mean_confidence": "", "method": method or "", "error": str(exc)}
        except Exception as exc:  # an internal error in one scan must not stop the batch
            return {"scan": Path(scan).name, "status": "failed", "seconds": round(time.perf_counter() - t, 3),
                    "mean_confidence": "", "method": method or "",
                    "error": f"internal error: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"}


def run_batch(in_dir, out_dir, method=None, template="anny", workers: int = 2, address: str | None = None,
              units="auto", up="auto", max_seconds=None, progress: bool = True, html: bool = False, camera_eye=None) -> dict:
    """Register every scan of ``in_dir`` into ``out_dir`` on Ray; returns the summary dict. ``camera_eye``: (3,) a fixed
    depth camera's eye, the same for every scan (its frames), in their units and frame (``register``'s)."""
    import ray

    scans = find_scans(in_dir)
    out = Path(out_dir)
    if out.resolve() == Path(in_dir).resolve():
        raise MeshregError("OUT_DIR must differ from IN_DIR")
    if workers < 1:
        raise MeshregError("--workers must be at least 1")
    out.mkdir(parents=True, exist_ok=True)
    todo = [s for s in scans if not all(p.exists() for p in outputs_for(s, out))]
    rows = _previous_rows(out, {s.name for s in scans} - {s.name for s in todo})
    t0 = time.perf_counter()
    if todo:
        started_here = not ray.is_initialized()
        if started_here:
            ray.init(address=address, num_cpus=None if address else max(workers, 1), include_dashboard=False,
                     logging_level="ERROR", log_to_driver=False)
        try:
            actor = ray.remote(num_cpus=1)(Worker)
            pool = [actor.remote(method, template, units, up, max_seconds, 1, html, camera_eye) for _ in range(min(workers, len(todo)))]
            pending, queue = {}, list(todo)
            bar = _bar(len(todo), progress)
            for w in pool:  # one scan per worker in flight; the next goes to whoever finishes
                if queue:
                    s = queue.pop(0)
                    pending[w.register.remote(str(s), *map(str, outputs_for(s, out)))] = w
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                w = pending.pop(done[0])
                rows.append(ray.get(done[0]))
                if bar:
                    bar.update(1)
                if queue:
                    s = queue.pop(0)
                    pending[w.register.remote(str(s), *map(str, outputs_for(s, out)))] = w
            if bar:
                bar.close()
        finally:
            if started_here:
                ray.shutdown()
    rows.sort(key=lambda r: r["scan"])
    summary = {"scans": len(scans), "attempted_now": len(todo), "skipped_done": len(scans) - len(todo),
               "failed": sum(r["status"] == "failed" for r in rows), "workers": workers,
               "wall_seconds": round(time.perf_counter() - t0, 3),
               "throughput_scans_per_min": round(60 * len(todo) / max(time.perf_counter() - t0, 1e-9), 3) if todo else None,
               "rows": rows}
    _write_summary(out, summary)
    return summary


def _previous_rows(out: Path, names: set) -> list:
    """Rows of scans finished in an earlier run (from its summary.json), else minimal ones."""
    old = {}
    try:
        old = {r["scan"]: r for r in json.loads((out / "summary.json").read_text())["rows"]}
    except (OSError, ValueError, KeyError, TypeError):
        pass
    return [old.get(n, {"scan": n, "status": "ok", "seconds": "", "mean_confidence": "", "method": "", "error": ""}) for n in sorted(names)]


def _write_summary(out: Path, summary: dict) -> None:
    from meshreg.io_utils import atomic_path, save_json

    save_json(out / "summary.json", summary)
    with atomic_path(out / "summary.csv") as tmp, open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=SUMMARY_FIELDS)
        w.writeheader()
        for r in summary["rows"]:
            w.writerow({k: r.get(k, "") for k in SUMMARY_FIELDS})


def _bar(total, enabled):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc="batch", unit="scan")
