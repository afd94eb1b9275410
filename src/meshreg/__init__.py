"""meshreg: fit a template mesh to 3D scans and point clouds, with dense correspondences.

Shape glossary used in every docstring:

- ``V`` template vertices, ``F`` template faces, ``E`` template edges
- ``N`` scan points, ``M`` scan faces, ``L`` landmarks, ``B`` batch

Coordinates inside the library are metres, z up (Anny's frame). Everything that leaves
the library (files, :class:`Registration` vertices) is in the scan's own units and frame.
"""
from meshreg.errors import MeshregError
from meshreg.scan import Scan, load_scan
from meshreg.template import Template, load_template
from meshreg.registration import Registration
from meshreg.api import register

__version__ = "0.1.0"
__all__ = [
    "MeshregError",
    "Scan",
    "load_scan",
    "Template",
    "load_template",
    "Registration",
    "register",
]
