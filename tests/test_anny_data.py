"""Anny's constants cached on disk (meshreg.anny_data) and the body code that reads them instead of Anny."""
import numpy as np
import pytest
import torch

from meshreg import anny_data as ad


def test_cached_constants_are_annys(anny, tmp_path, monkeypatch):
    """Built, written and read back, the arrays are Anny's own; a truncated file is rebuilt."""
    monkeypatch.setenv("MESHREG_CACHE_DIR", str(tmp_path))
    built = ad.AnnyData(ad.build_arrays())
    ad.anny_data.cache_clear()
    try:
        ad.anny_data()  # writes the file
        path = ad.cache_path()
        ad.anny_data.cache_clear()
        loaded = ad.anny_data()  # reads it
        for d in (built, loaded):
            assert torch.equal(d.blendshapes, anny.blendshapes) and torch.equal(d.template_vertices, anny.template_vertices)
            assert d.bone_labels == list(anny.bone_labels) and d.phenotype_labels == list(anny.phenotype_labels)
            assert np.array_equal(d.faces, anny.faces.numpy()) and np.array_equal(d.bone_parents, list(anny.bone_parents))
            assert np.array_equal(d.vertex_bone_weights, anny.vertex_bone_weights.numpy())
            assert np.array_equal(d.reference_bone_orientations, anny.reference_bone_orientations.numpy())
        for k in ("cell_corner_coefficients", "chain_levels", "bone_orientation_blendshapes"):
            assert np.array_equal(getattr(built, k), getattr(loaded, k))
        assert len(loaded.cell_segments) == 16 and loaded.default_rest
        with open(path, "r+b") as f:  # truncated (a disk full, a killed writer)
            f.truncate(1000)
        ad.anny_data.cache_clear()
        assert torch.equal(ad.anny_data().blendshapes, anny.blendshapes)
    finally:
        ad.anny_data.cache_clear()


def test_unwritable_cache_keeps_the_data_in_memory(anny, tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    monkeypatch.setenv("MESHREG_CACHE_DIR", str(blocker / "cache"))
    ad.anny_data.cache_clear()
    try:
        assert ad.anny_data().bone_count == anny.bone_count
    finally:
        ad.anny_data.cache_clear()


def test_our_rest_bodies_and_local_ref_pose_equal_annys(anny):
    """The rest bodies (our forward, every rotation at zero) and the pose read back from posed bones
    (the chain inverted) against Anny's forward pass and ``get_pose_parameterization``."""
    from meshreg import anny_params, body
    from meshreg.kinematics import local_ref_rotations
    from meshreg.rotations import rotvec_to_rotmat

    ph = np.array([[0.5] * 6, [0.1, 0.9, 0.3, 0.8, 0.2, 0.6], [1.0, 0.0, 1.0, 0.0, 1.0, 0.0]])
    assert np.abs(anny_params.rest_bodies(ph) - body.pose_bodies(ph)).max() < 1e-12
    g = torch.Generator().manual_seed(0)
    pose = torch.randn((1, anny.bone_count, 3), generator=g, dtype=torch.float64) * 0.6
    rot, tr = torch.tensor([[0.3, -1.2, 2.0]], dtype=torch.float64), torch.tensor([[0.1, 0.2, 0.9]], dtype=torch.float64)
    rest = anny_params.rest_model(torch.as_tensor(ph[1:2]))
    _, poses = anny_params._bone_transforms(pose, rot, tr, rest)
    theirs = anny.get_pose_parameterization({"rest_bone_poses": rest["rest_bone_poses"], "bone_poses": poses}, "local-ref")
    ours = local_ref_rotations(poses.numpy())
    assert np.abs(ours - theirs[..., :3, :3].numpy()).max() < 1e-12
    assert np.abs(ours[0, 1:] - rotvec_to_rotmat(pose[0, 1:]).numpy()).max() < 1e-12  # the pose it was posed with
    assert np.abs(ours[0, 0] - rotvec_to_rotmat(rot[0]).numpy()).max() < 1e-12  # the root: the placement
