"""The inner solvers on their own: preconditioned CG (convergence, its negative-curvature
exit) and Newton-CG (quadratic convergence, the line search, the per-DOF stopping measure,
non-finite energies), on problems with known answers."""
import math

import numpy as np
import pytest
import torch

from cryptinfer.solver import NewtonOptions, newton_cg
from cryptinfer.solver.newton_cg import pcg

D = torch.float64


def _spd(n, cond, seed=0):
    g = np.random.default_rng(seed)
    q, _ = np.linalg.qr(g.standard_normal((n, n)))
    return torch.as_tensor(q @ np.diag(np.geomspace(1.0, cond, n)) @ q.T, dtype=D)


def test_pcg_solves_spd_systems_and_a_preconditioner_helps():
    A = _spd(60, 1e4)
    b = torch.as_tensor(np.random.default_rng(1).standard_normal(60), dtype=D)
    x_ref = torch.linalg.solve(A, b)
    p, it, status = pcg(lambda v: A @ v, b, lambda r: r, 1e-10, 500)
    assert status == "converged" and float((p - x_ref).norm() / x_ref.norm()) < 1e-6
    d = torch.diag(A)
    Ad = A * 0 + torch.diag(d) + 1e-3 * (A - torch.diag(d))   # nearly diagonal: Jacobi is almost exact
    pj, itj, sj = pcg(lambda v: Ad @ v, b, lambda r: r / torch.diag(Ad), 1e-10, 500)
    p0, it0, _ = pcg(lambda v: Ad @ v, b, lambda r: r, 1e-10, 500)
    assert sj == "converged" and itj < it0
    assert float((Ad @ pj - b).norm() / b.norm()) <= 1e-10 * 1.01


def test_pcg_negative_curvature_exit():
    A = torch.diag(torch.tensor([1.0, 2.0, -3.0], dtype=D))
    b = torch.ones(3, dtype=D)
    p, it, status = pcg(lambda v: A @ v, b, lambda r: r, 1e-12, 50)
    assert status == "negative_curvature"
    # on the first iteration there is no iterate: the caller takes the preconditioned gradient
    A1 = -torch.eye(3, dtype=D)
    p1, it1, s1 = pcg(lambda v: A1 @ v, b, lambda r: r, 1e-12, 50)
    assert s1 == "negative_curvature" and p1 is None and it1 == 1


class _Fn:
    """An objective with the interface newton_cg uses, from a torch function of z."""

    def __init__(self, f):
        self.fn, self.nfev, self.ngev, self.nhvp = f, 0, 0, 0

    def f(self, z):
        self.nfev += 1
        with torch.no_grad():
            return float(self.fn(z))

    def f_and_grad(self, z):
        self.nfev += 1
        self.ngev += 1
        zz = z.detach().requires_grad_(True)
        e = self.fn(zz)
        (g,) = torch.autograd.grad(e, zz)
        return float(e.detach()), g

    def set_point(self, z, blocks=False):
        self._z = z.detach()

    def hvp(self, v):
        self.nhvp += 1
        return torch.autograd.functional.hvp(self.fn, self._z, v)[1]

    def release(self):
        pass


def test_newton_on_a_quadratic_takes_one_step():
    A = _spd(20, 1e3)
    c = torch.linspace(-1, 1, 20, dtype=D)
    obj = _Fn(lambda z: 0.5 * z @ (A @ z) - c @ z)
    r = newton_cg(obj, torch.zeros(20, dtype=D), 1e-9, NewtonOptions(cg_rtol=1e-12, max_cg=200, precond="none"))
    assert r.success and r.nit == 1
    assert float((r.x - torch.linalg.solve(A, c)).abs().max()) < 1e-8


def test_newton_converges_quadratically_on_rosenbrock():
    def rosen(z):
        return (100 * (z[1:] - z[:-1] ** 2) ** 2 + (1 - z[:-1]) ** 2).sum()
    gmax = []
    # the 2-D function: one minimum, at (1, 1) (the 4-D one has a second, near (-0.78, 0.61, ...))
    r = newton_cg(_Fn(rosen), torch.tensor([-1.2, 1.0], dtype=D), 1e-10,
                  NewtonOptions(max_iter=200, precond="none", cg_rtol=0.5), callback=lambda i: gmax.append(i["gmax"]))
    assert r.success and float((r.x - 1).abs().max()) < 1e-8
    # the last steps: each gradient at most about the square of the one before (scaled)
    tail = [g for g in gmax if g < 1e-2][-3:]
    assert len(tail) >= 2 and all(b < 10 * a * a + 1e-10 for a, b in zip(tail, tail[1:]))


def test_stopping_measure_uses_the_per_dof_scale():
    """``gscale``: the stopping test is max|g / s|; with large scales a loose point suffices."""
    A = torch.diag(torch.tensor([1.0, 100.0], dtype=D))
    obj = _Fn(lambda z: 0.5 * z @ (A @ z) - z.sum())
    z0 = torch.tensor([0.9, 0.0], dtype=D)   # gradient (-0.1, -1)
    loose = newton_cg(obj, z0, 0.2, NewtonOptions(precond="none"), gscale=torch.tensor([1.0, 10.0], dtype=D))
    assert loose.success and loose.nit == 0            # max(0.1 / 1, 1 / 10) = 0.1 <= 0.2
    tight = newton_cg(obj, z0, 0.2, NewtonOptions(precond="none"))
    assert tight.success and tight.nit >= 1            # max(0.1, 1) = 1 > 0.2
    with pytest.raises(ValueError, match="gscale"):
        newton_cg(obj, z0, 0.2, gscale=torch.ones(3, dtype=D))


def test_non_finite_start_and_barrier():
    """An infinite start is reported, not iterated; an energy that is +inf beyond a barrier is
    backtracked from and the minimum inside is found."""
    bad = newton_cg(_Fn(lambda z: (z ** 2).sum() / 0.0), torch.ones(2, dtype=D), 1e-8)
    assert not bad.success and bad.status == 3

    def barrier(z):   # log barrier at z = 2, minimum at z = 1 + ... inside
        return torch.where(z < 2, (z - 1.5) ** 2 - 0.1 * torch.log(2 - z), torch.full_like(z, math.inf)).sum()
    r = newton_cg(_Fn(barrier), torch.zeros(3, dtype=D), 1e-10, NewtonOptions(precond="none"))
    assert r.success and bool((r.x < 2).all())
    g = 2 * (r.x - 1.5) + 0.1 / (2 - r.x)
    assert float(g.abs().max()) < 1e-9
