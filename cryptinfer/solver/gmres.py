"""Restarted flexible GMRES with right preconditioning, in torch (any device and dtype).

For the nonsymmetric systems of implicit differentiation (:mod:`cryptinfer.inference.implicit`):
the reduced Hessian plus the derivative of the position-dependent basis.
"""
from __future__ import annotations

import torch

__all__ = ["gmres"]


def gmres(matvec, b: torch.Tensor, M=None, rtol: float = 1e-10, restart: int = 60, maxiter: int = 2000,
          atol: float = 0.0):
    """Solve ``A y = b`` with ``A`` given by ``matvec``; ``M ~ A^-1`` is applied on the right.

    Flexible GMRES (Saad 1993): the preconditioned directions ``z_j = M(v_j)`` are kept and
    the iterate is their combination, so a preconditioner that is linear only up to its
    round-off (a sparse LU with a Woodbury correction) does not stall the solve. Returns
    ``(y, iterations, status)``, status ``"converged"`` (the true residual ``|b - A y| <=
    max(rtol |b|, atol)``, recomputed after every cycle; ``atol`` lets a right-hand side
    that is itself at round-off level, such as a projection that nearly vanishes, count as
    solved) or ``"maxiter"``. Gram-Schmidt Arnoldi with one
    re-orthogonalisation pass; the small least-squares problem is solved in float64 on the
    host after every iteration (its size is at most ``restart``).
    """
    if int(restart) != restart or restart < 1 or maxiter < 1:
        raise ValueError(f"restart and maxiter must be integers >= 1, got {restart!r}, {maxiter!r}")
    M = (lambda v: v) if M is None else M
    y = torch.zeros_like(b)
    bnorm = float(torch.linalg.vector_norm(b))
    tol = max(rtol * bnorm, float(atol))
    if bnorm <= tol:
        return y, 0, "converged"
    total = 0
    r = b.clone()
    while True:
        beta = float(torch.linalg.vector_norm(r))
        if beta <= tol:
            return y, total, "converged"
        if total >= maxiter:
            return y, total, "maxiter"
        Vs, Zs = [r / beta], []
        H = torch.zeros(restart + 1, restart, dtype=torch.float64)
        coef = None
        for j in range(restart):
            Zs.append(M(Vs[j]))
            w = matvec(Zs[j])
            total += 1
            for _ in range(2):
                for i in range(j + 1):
                    h = torch.dot(w, Vs[i])
                    H[i, j] += float(h)
                    w = w - h * Vs[i]
            hn = float(torch.linalg.vector_norm(w))
            H[j + 1, j] = hn
            e1 = torch.zeros(j + 2, dtype=torch.float64)
            e1[0] = beta
            coef = torch.linalg.lstsq(H[: j + 2, : j + 1], e1[:, None]).solution[:, 0]
            res = float(torch.linalg.vector_norm(H[: j + 2, : j + 1] @ coef - e1))
            if res <= tol or hn == 0.0 or total >= maxiter:
                break
            Vs.append(w / hn)
        y = y + sum(float(coef[i]) * Zs[i] for i in range(coef.numel()))
        r = b - matvec(y)
