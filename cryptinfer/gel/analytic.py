"""Known answers for the gel: an elastic layer on a rigid base under a harmonic surface load.

Plane-strain linear elasticity of a layer ``-h <= z <= 0`` bonded to a rigid base at
``z = -h`` (``u = 0``), loaded on its free top ``z = 0`` by the normal pressure
``p(x) = p0 cos(k x)`` (traction ``-p0 cos(kx) e_z``, pushing into the layer where positive)
with no shear. Separation of variables in the Navier equations
``(lam + mu) grad div u + mu lap u = 0`` gives ``u_x = U(z) sin(kx)``,
``u_z = W(z) cos(kx)`` with

    mu U'' = (lam + 2 mu) k^2 U + (lam + mu) k W'
    (lam + 2 mu) W'' = mu k^2 W - (lam + mu) k U'

whose solutions are ``(A + B z) e^{kz} + (C + D z) e^{-kz}`` (the classical layered
elastic system of Burmister, J. Appl. Phys. 16, 89-94, 1945; see also K. L. Johnson,
*Contact Mechanics*, CUP 1985, §2.9 for the harmonic load on a half-space, the limit
``kh -> inf``). Here the first-order system is propagated exactly with a matrix
exponential from the base and the two top conditions ``U'(0) = k W(0)`` (no shear) and
``(lam + 2 mu) W'(0) + lam k U(0) = -p0`` fix the two free amplitudes: exact to round-off,
for any ``lam / mu`` (also near incompressibility).

On a finite box ``0 <= x <= pi / k`` the same field satisfies roller conditions on the
sides ``x = 0`` and ``x = pi / k`` (``u_x = 0``, no shear), so a finite-element block with
rollers reproduces it without truncation error.
"""
from __future__ import annotations

import numpy as np
from scipy.linalg import expm

__all__ = ["layer_harmonic_load"]


def layer_harmonic_load(k: float, h: float, lam: float, mu: float, p0: float, z):
    """Amplitudes ``(U(z), W(z))`` of the layer solution (see the module docstring).

    ``k`` (1/um) wavenumber, ``h`` (um) thickness, ``lam, mu`` (kPa) Lamé moduli, ``p0``
    (kPa) load amplitude, ``z`` (um) array of depths in ``[-h, 0]``. Displacements in um:
    ``u_x = U(z) sin(kx)``, ``u_z = W(z) cos(kx)``; ``W(0) < 0`` for ``p0 > 0`` (the
    surface moves down under the pressure).
    """
    C = lam + 2 * mu
    M = np.array([[0, 1, 0, 0],
                  [C * k * k / mu, 0, 0, (lam + mu) * k / mu],
                  [0, 0, 0, 1],
                  [0, -(lam + mu) * k / C, mu * k * k / C, 0]], dtype=np.float64)
    P = expm(M * h)  # y(0) = P y(-h), y = (U, U', W, W')
    # y(-h) = (0, a, 0, b): columns 1 and 3 of P
    A = np.array([[P[1, 1] - k * P[2, 1], P[1, 3] - k * P[2, 3]],
                  [C * P[3, 1] + lam * k * P[0, 1], C * P[3, 3] + lam * k * P[0, 3]]])
    a, b = np.linalg.solve(A, np.array([0.0, -p0]))
    y0 = np.array([0.0, a, 0.0, b])
    z = np.atleast_1d(np.asarray(z, dtype=np.float64))
    Y = np.stack([expm(M * (zz + h)) @ y0 for zz in z])
    return Y[:, 0], Y[:, 2]
