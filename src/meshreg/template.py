"""Templates: Anny's default body (the default) or any mesh file.

Topology-only data (edges, the coarse working mesh, its embedding) is computed once per
template and cached on the object.
"""
from __future__ import annotations

import dataclasses
import functools
import os

import numpy as np

from meshreg import geometry
from meshreg.errors import MeshregError


@dataclasses.dataclass(eq=False)
class Template:
    """A template mesh in metres, z up (canonical frame).

    vertices: (V, 3); faces: (F, 3) int64; parts: (V,) int index into part_names, or None.
    """

    vertices: np.ndarray
    faces: np.ndarray
    name: str = "mesh"
    parts: np.ndarray | None = None
    part_names: tuple = ()

    @functools.cached_property
    def edges(self) -> np.ndarray:
        """(E, 2) unique undirected edges."""
        return geometry.unique_edges(self.faces)

    @property
    def size(self) -> float:
        """Largest extent in metres."""
        return float(np.ptp(self.vertices, axis=0).max())

    def with_vertices(self, vertices: np.ndarray) -> "Template":
        """The same topology with new vertex positions (V, 3), sharing topology caches (built from
        the original's vertices, so they do not depend on which copy asks first)."""
        new = Template(np.asarray(vertices, np.float64), self.faces, self.name, self.parts, self.part_names)
        new.__dict__["edges"] = self.edges
        new.__dict__["_topology_vertices"] = self._topology_source().vertices
        for key in ("_coarse", "_solvers"):
            new.__dict__[key] = self.__dict__.setdefault(key, {})
        return new

    def _topology_source(self) -> "Template":
        """The template whose vertex positions shape the topology caches (the original of any copy)."""
        base = self.__dict__.get("_topology_vertices")
        return self if base is None else Template(base, self.faces, self.name)

    def coarse(self, n_vertices: int) -> "CoarseTemplate":
        """A decimated working copy with at most ``n_vertices`` vertices, cached per size; the same
        for every copy made by :meth:`with_vertices` (decimated from the original's positions)."""
        cache = self.__dict__.setdefault("_coarse", {})
        if n_vertices not in cache:
            cache[n_vertices] = CoarseTemplate.cached(self._topology_source(), n_vertices)
        return cache[n_vertices]


COARSE_FORMAT = 1  # the layout of CoarseTemplate's cache files (part of their key)


@dataclasses.dataclass(eq=False)
class CoarseTemplate:
    """A decimated copy of a template and the embedding of the full vertices in it.

    vertices: (Vc, 3); faces: (Fc, 3); edges: (Ec, 2);
    embed_faces: (V,) coarse face holding each full vertex's closest point;
    embed_bary: (V, 3) barycentric coordinates of that point.
    """

    vertices: np.ndarray
    faces: np.ndarray
    edges: np.ndarray
    embed_faces: np.ndarray
    embed_bary: np.ndarray
    source_faces: np.ndarray  # (Vc, 3) full-template triangle holding each coarse vertex
    source_bary: np.ndarray  # (Vc, 3)

    @classmethod
    def cached(cls, template: Template, n_vertices: int) -> "CoarseTemplate":
        """:meth:`build`, read from meshreg's cache folder where an earlier process built the same one (the
        template's vertices, faces and ``n_vertices`` alike; ~0.4 s saved on Anny), else built and written there."""
        import hashlib
        import importlib.metadata
        import os

        from meshreg.anny_data import cache_root, write_cache

        try:  # the decimation's own version: another may decimate otherwise
            tool = importlib.metadata.version("fast_simplification").encode()
        except importlib.metadata.PackageNotFoundError:
            tool = b"?"
        key = hashlib.sha256(b"%d %d %s " % (COARSE_FORMAT, n_vertices, tool) + np.ascontiguousarray(template.vertices).tobytes()
                             + np.ascontiguousarray(template.faces).tobytes()).hexdigest()[:24]
        path = os.path.join(cache_root(), f"coarse-{key}.npz")
        names = [f.name for f in dataclasses.fields(cls)]
        try:
            with np.load(path, allow_pickle=False) as f:
                return cls(**{k: f[k] for k in names})
        except Exception:  # missing, truncated or of another layout: built below
            pass
        out = cls.build(template, n_vertices)
        write_cache(path, {k: getattr(out, k) for k in names})
        return out

    @classmethod
    def build(cls, template: Template, n_vertices: int) -> "CoarseTemplate":
        v, f = template.vertices, template.faces
        if len(v) > n_vertices:
            import fast_simplification

            reduction = 1.0 - n_vertices / len(v)
            v, f = fast_simplification.simplify(v, f, target_reduction=reduction, agg=5)
            v = np.asarray(v, np.float64)
            f = np.asarray(f, np.int64)
            used = np.unique(f)
            remap = -np.ones(len(v), np.int64)
            remap[used] = np.arange(len(used))
            v, f = v[used], remap[f]
        ef, eb = embed_points(template.vertices, v, f)
        sf, sb = embed_points(v, template.vertices, template.faces)
        return cls(vertices=v, faces=f, edges=geometry.unique_edges(f), embed_faces=ef, embed_bary=eb,
                   source_faces=template.faces[sf], source_bary=sb)

    def vertices_for(self, full_vertices: np.ndarray) -> np.ndarray:
        """(Vc, 3) coarse vertex positions following a full-resolution shape (V, 3)."""
        return np.einsum("ck,ckd->cd", self.source_bary, full_vertices[self.source_faces])

    def upsample(self, coarse_values: np.ndarray) -> np.ndarray:
        """(Vc, ...) per-coarse-vertex values -> (V, ...) by barycentric interpolation."""
        tri = self.faces[self.embed_faces]  # (V, 3)
        return np.einsum("vk,vk...->v...", self.embed_bary, coarse_values[tri])


def embed_points(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray):
    """Closest point of each of ``points`` (P, 3) on the mesh: face (P,), barycentric (P, 3)."""
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    closest, _, fid = trimesh.proximity.closest_point(mesh, points)
    bary = trimesh.triangles.points_to_barycentric(vertices[faces[fid]], closest)
    bary = np.clip(np.nan_to_num(bary, nan=1 / 3), 0, 1)
    bary /= bary.sum(axis=1, keepdims=True)
    return fid.astype(np.int64), bary


ANNY_SIZE = 1.6251997387581523  # m: load_template("anny").size, known before torch is imported (checked by a test)


def load_template(spec: str | os.PathLike = "anny", frame=None) -> Template:
    """``"anny"`` (default), ``"anny-hand"`` (Anny's right hand, 1,602 vertices) or a mesh file path.

    A mesh-file template is taken to be in the scan's units and frame: pass the scan's
    :class:`~meshreg.prepare.Frame` to bring it to the canonical frame.
    """
    if str(spec) == "anny":
        return _anny_template()
    if str(spec) == "anny-hand":
        return _anny_hand_template()
    from meshreg.scan import load_scan

    scan = load_scan(spec)
    if not scan.is_mesh:
        raise MeshregError(f"{spec}: a template must be a mesh with faces, not a point cloud")
    v = scan.points if frame is None else frame.to_canonical(scan.points)
    return Template(vertices=v, faces=scan.faces, name=os.path.basename(str(spec)))


@functools.lru_cache(maxsize=1)
def _anny_template() -> Template:
    from meshreg import body

    return Template(
            vertices=body.rest_vertices().copy(),
            faces=body.faces(),
            name="anny",
            parts=body.vertex_sided_parts(),  # the report's coverage per part, the limbs by side
            part_names=body.SIDED_PART_NAMES,
        )


@functools.lru_cache(maxsize=1)
def _anny_hand_template() -> Template:
    """Anny's right hand cut from the body mesh (mean phenotype, rest pose), in the body's frame."""
    from meshreg import body

    idx, faces = body.hand_subset("R")
    return Template(vertices=body.rest_vertices()[idx].copy(), faces=faces, name="anny-hand")
