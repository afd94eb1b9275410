"""PNG pictures of a registered mesh: front and side views coloured by a per-vertex value."""
from __future__ import annotations

import numpy as np


def render_views(path, vertices, faces, values=None, label="error (mm)", vmax=None, title=None, forbid=()):
    """Write a PNG with front (looking along +y) and side (along -x) views.

    vertices: (V, 3) z up; faces: (F, 3); values: (V,) per-vertex scalars (None: grey).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    from meshreg.geometry import face_normals

    v = np.asarray(vertices, float)
    fn = face_normals(v, faces)
    fig, axes = plt.subplots(1, 2, figsize=(8, 6), dpi=110)
    cmap = plt.get_cmap("turbo")
    if values is not None:
        fv = np.asarray(values, float)[faces].mean(axis=1)
        vmax = float(np.quantile(values, 0.98)) if vmax is None else vmax
        vmax = max(vmax, 1e-9)
    for ax, (name, view, right) in zip(axes, [("front", np.array([0, -1.0, 0]), 0), ("side", np.array([1.0, 0, 0]), 1)]):
        # camera looks from `view` towards the origin; screen x = world axis `right`, screen y = z
        depth = v[faces].mean(axis=1) @ view
        order = np.argsort(depth)  # far first
        sx = v[:, right] * (1 if name == "front" else -1)
        tri = np.stack([sx[faces], v[faces][:, :, 2]], axis=-1)[order]
        shade = np.clip(np.abs(fn[order] @ view) * 0.7 + 0.3, 0, 1)[:, None]
        if values is None:
            colors = np.c_[np.repeat(shade, 3, axis=1) * 0.85, np.ones(len(order))]
        else:
            colors = cmap(np.clip(fv[order] / vmax, 0, 1))
            colors[:, :3] *= shade
        ax.add_collection(PolyCollection(tri, facecolors=colors, edgecolors="none", antialiased=False))
        ax.set_xlim(sx.min() - 0.05 * np.ptp(sx), sx.max() + 0.05 * np.ptp(sx))
        ax.set_ylim(v[:, 2].min() - 0.03 * np.ptp(v[:, 2]), v[:, 2].max() + 0.03 * np.ptp(v[:, 2]))
        ax.set_aspect("equal")
        ax.set_axis_off()
        ax.set_title(name)
    if values is not None:
        sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, vmax))
        fig.colorbar(sm, ax=axes, shrink=0.7, label=label)
    if title:
        fig.suptitle(title, fontsize=10)
    save_figure(fig, path, forbid)


def save_figure(fig, path, forbid=(), dpi=None) -> None:
    """Write a matplotlib figure as PNG through an atomic rename, then close it."""
    import matplotlib.pyplot as plt

    from meshreg.io_utils import atomic_path

    with atomic_path(path, forbid) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    plt.close(fig)


def line_plot(path, series: dict, xlabel: str, ylabel: str, title: str | None = None, log_y: bool = True,
              bold: str | None = None) -> None:
    """A PNG of curves {label: (x (T,), y (T,))}; ``bold`` names the one drawn thick and black."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for label, (x, y) in series.items():
        style = {"color": "k", "lw": 2.5} if label == bold else {"lw": 1.2}
        ax.plot(x, y, label=label, **style)
    if log_y:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.grid(alpha=0.3)
    if len(series) > 1:
        ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=100)
