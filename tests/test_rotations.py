"""Our rotation maps and L-BFGS against the implementations they replace (roma's, torch.optim's)."""
import numpy as np
import pytest
import torch

from meshreg.lbfgs import LBFGS
from meshreg.rotations import rotmat_to_rotvec, rotvec_to_rotmat


def _rotvecs(dtype, n=4000, seed=0):
    """Rotation vectors of angles from 0 to pi (and below the first-order threshold)."""
    g = torch.Generator().manual_seed(seed)
    axis = torch.randn(n, 3, generator=g, dtype=torch.float64)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    angle = torch.cat([torch.rand(n // 4, generator=g, dtype=torch.float64) * 1e-6, torch.rand(n - n // 4, generator=g, dtype=torch.float64) * np.pi])
    return (axis * angle[:, None]).to(dtype)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_rotation_maps_equal_romas(dtype):
    roma = pytest.importorskip("roma")
    v = _rotvecs(dtype)
    r = rotvec_to_rotmat(v)
    assert torch.equal(r, roma.rotvec_to_rotmat(v))  # the same operations: bit for bit
    assert torch.equal(rotmat_to_rotvec(r), roma.rotmat_to_rotvec(r))
    eye = torch.eye(3, dtype=dtype)
    assert (r @ r.transpose(-1, -2) - eye).abs().max() < (1e-5 if dtype == torch.float32 else 1e-12)
    back = rotmat_to_rotvec(r)
    big = v.norm(dim=-1) > 1e-3  # the round trip (angles under pi)
    tol = 2e-3 if dtype == torch.float32 else 1e-9
    assert (back[big] - v[big]).abs().max() < tol
    assert rotvec_to_rotmat(v.reshape(2, -1, 3)).shape == (2, len(v) // 2, 3, 3)


def test_rotation_gradients_finite_at_zero_and_equal_romas():
    roma = pytest.importorskip("roma")
    for v0 in (torch.zeros(5, 3, dtype=torch.float64), _rotvecs(torch.float64, 40)):
        grads = []
        for f in (rotvec_to_rotmat, roma.rotvec_to_rotmat):
            v = v0.clone().requires_grad_()
            (f(v) * torch.arange(9, dtype=torch.float64).reshape(3, 3)).sum().backward()
            grads.append(v.grad)
        assert torch.isfinite(grads[0]).all()
        assert torch.allclose(grads[0], grads[1], atol=1e-12)
    r = torch.eye(3, dtype=torch.float64).repeat(4, 1, 1).requires_grad_()
    rotmat_to_rotvec(r).sum().backward()  # the identity: angle 0
    assert torch.isfinite(r.grad).all()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_lbfgs_takes_torchs_steps(dtype):
    """The same iterates as torch.optim.LBFGS (strong Wolfe) over several steps, its state carried over."""

    def iterates(make):
        torch.manual_seed(0)
        a = torch.randn(7, dtype=dtype).requires_grad_()
        b = torch.randn(3, 2, dtype=dtype).requires_grad_()
        opt = make([a, b])
        out = []

        def closure():
            opt.zero_grad()
            loss = 3 * (a[:6].reshape(3, 2) - b).square().sum() + torch.cos(a).sum() + b.pow(4).sum() + a[6] ** 2
            loss.backward()
            return loss

        for _ in range(4):
            loss = float(opt.step(closure).detach())  # the loss at the step's start
            out.append(torch.cat([a.detach(), b.detach().ravel(), torch.tensor([loss], dtype=dtype)]))
        return torch.stack(out)

    kw = dict(lr=1.0, max_iter=6, history_size=5, tolerance_grad=1e-10, tolerance_change=1e-13)
    ours = iterates(lambda p: LBFGS(p, **kw))
    theirs = iterates(lambda p: torch.optim.LBFGS(p, line_search_fn="strong_wolfe", **kw))
    assert torch.equal(ours, theirs)
    assert (ours[1:, -1] < ours[:-1, -1]).all()  # and it descends
