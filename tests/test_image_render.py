"""The synthetic-image renderer for single-image LVD (issue 9): the rasteriser against a brute-force
reference, the mask against the projected vertices, the camera, normals and mask augmentation."""
import numpy as np
import pytest
import trimesh

from meshreg import image_render as R


def _brute_force(pixels, depth, faces, size):
    """Per pixel centre, every triangle: the nearest covering triangle's depth (inf if none)."""
    h, w = size
    out = np.full((h, w), np.inf)
    for y in range(h):
        for x in range(w):
            p = np.array([x + 0.5, y + 0.5])
            for f in faces:
                a, b, c = pixels[f]
                m = np.array([b - a, c - a]).T
                if abs(np.linalg.det(m)) < 1e-12:
                    continue
                l1, l2 = np.linalg.solve(m, p - a)
                if l1 >= 0 and l2 >= 0 and l1 + l2 <= 1:
                    out[y, x] = min(out[y, x], (1 - l1 - l2) * depth[f[0]] + l1 * depth[f[1]] + l2 * depth[f[2]])
    return out


def test_rasteriser_matches_a_brute_force_reference():
    sphere = trimesh.creation.icosphere(subdivisions=1, radius=0.4)
    v = sphere.vertices * [1.0, 0.6, 1.3] + [0.1, 0.0, 0.05]
    cam = R.framing_camera(v, (24, 20), yaw=17.0, fill=0.8)
    pix, depth = cam.project(v)
    ras = R.rasterise(pix, depth, sphere.faces, cam.size)
    ref = _brute_force(pix, depth, sphere.faces, cam.size)
    assert ras.mask.sum() > 100
    assert np.array_equal(ras.mask, np.isfinite(ref))
    assert np.allclose(ras.depth[ras.mask], ref[ras.mask], atol=1e-9)
    # the barycentric weights give back each pixel's depth
    z = (ras.bary * depth[sphere.faces[np.maximum(ras.face, 0)]]).sum(-1)
    assert np.allclose(z[ras.mask], ras.depth[ras.mask])


@pytest.mark.parametrize("yaw", [0.0, 90.0, 215.0])
def test_the_mask_matches_the_projected_body(yaw):
    from scipy import ndimage

    from meshreg import body

    v, f = body.rest_vertices(), body.faces()
    cam = R.framing_camera(v, (96, 80), yaw=yaw)
    out = R.render(v, f, cam, np.random.default_rng(1))
    pix, _ = cam.project(v)
    assert (pix > 0).all() and (pix[:, 0] < 80).all() and (pix[:, 1] < 96).all()  # framed
    ij = np.floor(pix).astype(int)
    on = out.mask[ij[:, 1], ij[:, 0]].mean()
    near = ndimage.binary_dilation(out.mask, iterations=2)[ij[:, 1], ij[:, 0]].mean()
    # every vertex projects onto the mask or next to it (outline vertices and fingers thinner than a pixel)
    assert on > 0.8 and near == 1.0, (on, near)
    ys, xs = np.nonzero(out.mask)
    assert abs(xs.min() - pix[:, 0].min()) < 1.5 and abs(xs.max() + 1 - pix[:, 0].max()) < 1.5
    assert abs(ys.min() - pix[:, 1].min()) < 1.5 and abs(ys.max() + 1 - pix[:, 1].max()) < 1.5
    n = out.normals[out.mask]
    assert np.allclose(np.linalg.norm(n, axis=1), 1, atol=1e-4)
    assert (n[:, 2] < 0.2).mean() > 0.95  # the visible surface faces the camera
    assert out.image.shape == (96, 80, 3) and out.image.dtype == np.float32 and 0 <= out.image.min() <= out.image.max() <= 1


def test_camera_framing_and_yaw():
    v = trimesh.creation.icosphere(subdivisions=2).vertices * [0.2, 0.1, 0.9]
    cam = R.framing_camera(v, (64, 64), fill=0.5)
    pix, _ = cam.project(v)
    assert np.allclose(pix[:, 1].min(), 16, atol=1e-6) and np.allclose(pix[:, 1].max(), 48, atol=1e-6)  # half the height
    assert np.allclose(cam.project(cam.centre[None])[0], [[32, 32]])
    turned = R.framing_camera(v, (64, 64), yaw=90.0)
    c = turned.to_camera(np.array([[1.0, 0.0, 0.0]]) + turned.centre)
    assert np.allclose(c, [[0.0, 0.0, 1.0]], atol=1e-12)  # +x turned by 90 degrees looks away (depth)


def test_mask_augmentation():
    mask = np.zeros((128, 128), bool)
    mask[20:110, 50:80] = True
    before = mask.copy()
    assert np.array_equal(R.augment_mask(mask, np.random.default_rng(0), strength=0), mask)
    changed = [R.augment_mask(mask, np.random.default_rng(s)) for s in range(8)]
    assert np.array_equal(mask, before)  # the input is untouched
    iou = [np.logical_and(c, mask).sum() / np.logical_or(c, mask).sum() for c in changed]
    assert min(iou) > 0.5 and sum(i < 0.999 for i in iou) >= 6
