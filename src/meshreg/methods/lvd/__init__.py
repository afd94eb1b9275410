"""Learned Vertex Descent (Corona et al., ECCV 2022), localised: each template vertex predicts its
own step toward the scan from features of a distance-field grid (O(V) per iteration)."""
from meshreg.methods.lvd.model import LVD, LvdConfig  # noqa: F401
