"""L-BFGS with a strong-Wolfe line search, for the Anny fits.

``torch.optim.LBFGS``'s iteration, step for step (its line search, ``torch.optim.lbfgs._strong_wolfe``,
is called as is; ``tests/test_lbfgs.py`` checks that both give the same iterates), without
``torch.optim.Optimizer``: its methods import torch's compiler stack (``torch._dynamo``, ~1 s) on
their first call, which was a fifteenth of a registration's wall time.
"""
from __future__ import annotations

import torch
from torch.optim.lbfgs import _strong_wolfe


class LBFGS:
    """Minimises ``closure()`` (which zeroes the gradients, evaluates the loss and calls backward) over
    ``params`` (leaf tensors), at most ``max_iter`` iterations and ``max_eval`` evaluations a
    :meth:`step`. ``state`` carries the curvature pairs and the last direction ``d`` from one
    :meth:`step` to the next, as ``torch.optim.LBFGS``'s state of its first parameter."""

    def __init__(self, params, lr: float = 1.0, max_iter: int = 20, max_eval: int | None = None,
                 tolerance_grad: float = 1e-7, tolerance_change: float = 1e-9, history_size: int = 100):
        self.params = list(params)
        self.lr, self.max_iter = float(lr), int(max_iter)
        self.max_eval = max_iter * 5 // 4 if max_eval is None else int(max_eval)
        self.tolerance_grad, self.tolerance_change, self.history_size = tolerance_grad, tolerance_change, history_size
        self.state: dict = {"func_evals": 0, "n_iter": 0}

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    def _flat_grad(self) -> torch.Tensor:
        return torch.cat([p.new(p.numel()).zero_() if p.grad is None else p.grad.view(-1) for p in self.params], 0)

    def _add(self, step: float, update: torch.Tensor) -> None:
        offset = 0
        for p in self.params:
            p.add_(update[offset:offset + p.numel()].view_as(p), alpha=step)
            offset += p.numel()

    def _evaluate(self, closure, x, t, d):
        """Loss and flat gradient at the parameters ``x`` + ``t`` ``d``; the parameters are left at ``x``."""
        self._add(t, d)
        loss = float(closure())
        grad = self._flat_grad()
        for p, saved in zip(self.params, x):
            p.copy_(saved)
        return loss, grad

    @torch.no_grad()
    def step(self, closure):
        """Up to ``max_iter`` iterations; returns the loss at the start."""
        closure = torch.enable_grad()(closure)
        state = self.state
        orig_loss = closure()
        loss = float(orig_loss)
        evals = 1
        state["func_evals"] += 1
        flat_grad = self._flat_grad()
        if flat_grad.abs().max() <= self.tolerance_grad:
            return orig_loss
        d, t, ro, h_diag = state.get("d"), state.get("t"), state.get("ro"), state.get("H_diag")
        old_dirs, old_stps = state.get("old_dirs"), state.get("old_stps")
        prev_grad, prev_loss = state.get("prev_flat_grad"), state.get("prev_loss")
        n_iter = 0
        while n_iter < self.max_iter:
            n_iter += 1
            state["n_iter"] += 1
            if state["n_iter"] == 1:  # steepest descent
                d = flat_grad.neg()
                old_dirs, old_stps, ro, h_diag = [], [], [], 1
            else:  # a new curvature pair, then the two-loop recursion
                y = flat_grad.sub(prev_grad)
                s = d.mul(t)
                ys = y.dot(s)
                if ys > 1e-10:
                    if len(old_dirs) == self.history_size:
                        old_dirs.pop(0)
                        old_stps.pop(0)
                        ro.pop(0)
                    old_dirs.append(y)
                    old_stps.append(s)
                    ro.append(1.0 / ys)
                    h_diag = ys / y.dot(y)
                al = state.setdefault("al", [None] * self.history_size)
                q = flat_grad.neg()
                for i in range(len(old_dirs) - 1, -1, -1):
                    al[i] = old_stps[i].dot(q) * ro[i]
                    q.add_(old_dirs[i], alpha=-al[i])
                d = r = torch.mul(q, h_diag)
                for i in range(len(old_dirs)):
                    be_i = old_dirs[i].dot(r) * ro[i]
                    r.add_(old_stps[i], alpha=al[i] - be_i)
            if prev_grad is None:
                prev_grad = flat_grad.clone(memory_format=torch.contiguous_format)
            else:
                prev_grad.copy_(flat_grad)
            prev_loss = loss
            t = min(1.0, 1.0 / flat_grad.abs().sum()) * self.lr if state["n_iter"] == 1 else self.lr
            gtd = flat_grad.dot(d)
            if gtd > -self.tolerance_change:
                break
            x_init = [p.clone(memory_format=torch.contiguous_format) for p in self.params]
            loss, flat_grad, t, ls_evals = _strong_wolfe(lambda x, t, d: self._evaluate(closure, x, t, d), x_init, t, d,
                                                         loss, flat_grad, gtd, max_ls=self.max_eval - evals)
            self._add(t, d)
            opt_cond = flat_grad.abs().max() <= self.tolerance_grad
            evals += ls_evals
            state["func_evals"] += ls_evals
            if n_iter == self.max_iter or evals >= self.max_eval or opt_cond:
                break
            if d.mul(t).abs().max() <= self.tolerance_change or abs(loss - prev_loss) < self.tolerance_change:
                break
        state.update(d=d, t=t, old_dirs=old_dirs, old_stps=old_stps, ro=ro, H_diag=h_diag, prev_flat_grad=prev_grad,
                     prev_loss=prev_loss)
        return orig_loss
