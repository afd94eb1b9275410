"""The one result record every method returns."""
from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass
class Registration:
    """A template fitted to a scan, in the scan's own units and frame.

    vertices: (V, 3) template vertices in template order, on the scan.
    faces: (F, 3) the template's faces.
    correspondences: (V,) index of each vertex's matched scan-target point, -1 where rejected.
    confidence: (V,) in [0, 1]; 0 where the vertex found no trusted match.
    history: one dict per iteration (stiffness, mean distance, inlier share, ...).
    timings: seconds per stage.
    settings: the method's options, as used.
    """

    vertices: np.ndarray
    faces: np.ndarray
    correspondences: np.ndarray
    confidence: np.ndarray
    method: str
    history: list = dataclasses.field(default_factory=list)
    timings: dict = dataclasses.field(default_factory=dict)
    settings: dict = dataclasses.field(default_factory=dict)
    units: str = "m"
    info: dict = dataclasses.field(default_factory=dict)

    def report(self) -> dict:
        """A JSON-ready summary (no per-vertex arrays)."""
        return {
            "method": self.method,
            "n_vertices": int(len(self.vertices)),
            "units": self.units,
            "timings_s": {k: round(float(v), 4) for k, v in self.timings.items()},
            "settings": self.settings,
            "mean_confidence": float(np.mean(self.confidence)) if len(self.confidence) else 0.0,
            "iterations": len(self.history),
            "history": self.history,
            **self.info,
        }
