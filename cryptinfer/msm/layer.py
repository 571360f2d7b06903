"""Batched, differentiable axisymmetric MSM: :func:`msm_solve` and :class:`MSMLayer`.

Solves the axisymmetric equilibrium (docs/msm.md, corrected weak form ``K u = -F``) for a batch
of radial traction profiles and returns the tensions of eqs. (11), (12).

Units (docs/physics.md §1): ``r`` in um, ``T_r`` in kPa (= nN/um^2), tensions in mN/m (= nN/um),
``u`` in um, Lamé moduli ``lam``, ``mu`` as 2D (membrane) moduli in mN/m.  With ``U = 0`` the
tensions depend on the moduli only through their ratios (scaling both scales ``u`` inversely).

Sign conventions: ``T_r`` is the radial traction exerted by the cells on the substrate,
positive along +e_r (outward), as in eq. (8): ``d sigma_rr/dr + (sigma_rr - sigma_tt)/r = T_r``.
Tensions are positive in tension.  ``sigma_0`` is added to both tensions (eqs. (11), (12)).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import torch
from torch import nn

from . import fem, fused
from .moduli import prepare_moduli
from .tridiag import tridiag_factor_rows
from .uncertainty import propagate_sd

log = logging.getLogger(__name__)

__all__ = ["MSMResult", "msm_solve", "MSMLayer", "prepare_moduli"]

SIGN_CONVENTION = (
    "T_r: radial traction exerted by the cells on the substrate, positive along +e_r "
    "(outward), eq. (8) of Supplementary note 2: d(sigma_rr)/dr + (sigma_rr - sigma_tt)/r = "
    "T_r. Tensions sigma_rr, sigma_tt positive in tension; sigma_0 is added to both.")


@dataclass
class MSMResult:
    """Result of an MSM solve.

    Shapes: ``B`` profiles (the leading dim is dropped when ``T_r`` was given as (M,)).

    Attributes
    ----------
    r : (M,) node radii, um.          r_mid : (M-1,) element midpoints, um.
    u : (B, M) auxiliary displacement, um (``u[..., 0] = 0``, ``u[..., -1] = U``).
    sigma_rr, sigma_tt : (B, M) radial and hoop tension at nodes, mN/m, including sigma_0.
    sigma_rr_mid, sigma_tt_mid : (B, M-1) the same at element midpoints, mN/m (``None`` if
        the solve was called with ``midpoints=False``).
    sigma_0 : (B,) uniform tension added, mN/m.
    sigma_0_node : (B,) int64 node index of the minimum radial tension (rule "min"), else -1.
    sigma_rr_sd, sigma_tt_sd : (B, M) or None: standard deviations propagated from ``T_sd``.
    options : dict, the full resolved configuration.
    """

    r: torch.Tensor
    r_mid: torch.Tensor
    u: torch.Tensor
    sigma_rr: torch.Tensor
    sigma_tt: torch.Tensor
    sigma_rr_mid: torch.Tensor | None
    sigma_tt_mid: torch.Tensor | None
    sigma_0: torch.Tensor
    sigma_0_node: torch.Tensor
    sigma_rr_sd: torch.Tensor | None = None
    sigma_tt_sd: torch.Tensor | None = None
    options: dict = field(default_factory=dict)


def _as_rows(T, M, dtype, device, name="T_r", check_finite=True):
    t = torch.as_tensor(T, dtype=dtype, device=device)
    if t.ndim not in (1, 2) or t.shape[-1] != M:
        raise ValueError(f"{name}: expected shape (M,) or (B, M) with M = {M} matching r, "
                         f"got {tuple(t.shape)}")
    if check_finite and not bool(torch.isfinite(t.detach().sum())) \
            and not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name}: contains NaN or inf")  # (one reduction in the normal case)
    return t


def _resolve_sigma0(sigma_0, srr, batch_shape, dtype, device):
    """Return (sigma_0 (*batch), node (*batch))."""
    if isinstance(sigma_0, str):
        if sigma_0 != "min":
            raise ValueError(f"sigma_0: expected 'min' or a value in mN/m, got {sigma_0!r}")
        mn, idx = srr.min(dim=0)
        return -mn, idx
    s0 = torch.as_tensor(sigma_0, dtype=dtype, device=device)
    s0 = s0.expand(batch_shape) if s0.ndim == 0 else s0
    if tuple(s0.shape) != tuple(batch_shape):
        raise ValueError(f"sigma_0: expected a scalar or shape {tuple(batch_shape)}, got "
                         f"{tuple(s0.shape)}")
    return s0, torch.full(tuple(batch_shape), -1, dtype=torch.long, device=device)


def _finish(g, out, T, U, sigma_0, squeeze, options, T_sd=None, lam_rows=None, mu_rows=None,
            jump_rtol=0.25):
    batch = out["u"].shape[1:]
    s0, node = _resolve_sigma0(sigma_0, out["sigma_rr"], batch, T.dtype, T.device)

    def tr(x, shift=True):
        # in place: x is a fresh intermediate whose value no backward formula needs
        y = x.add_(s0) if shift else x
        y = y.transpose(0, 1)  # (B, M) view of node-first storage
        return y[0] if squeeze else y

    res = MSMResult(
        r=g.r, r_mid=g.m[:, 0], u=tr(out["u"], False),
        sigma_rr=tr(out["sigma_rr"]), sigma_tt=tr(out["sigma_tt"]),
        sigma_rr_mid=tr(out["sigma_rr_mid"]), sigma_tt_mid=tr(out["sigma_tt_mid"]),
        sigma_0=s0[0] if squeeze else s0, sigma_0_node=node[0] if squeeze else node,
        options=options)
    return _add_sd(res, g, T, sigma_0, T_sd, lam_rows, mu_rows, jump_rtol)


def _add_sd(res, g, T, sigma_0, T_sd, lam_rows, mu_rows, jump_rtol):
    if T_sd is not None:
        sd = _as_rows(T_sd, g.r.shape[0], T.dtype, T.device, name="T_sd")
        fixed = res.sigma_0_node if isinstance(sigma_0, str) else None
        res.sigma_rr_sd, res.sigma_tt_sd = propagate_sd(
            g.r, sd, lam_rows, mu_rows, sigma_0_node=fixed, n_gauss=g.n_gauss,
            jump_rtol=jump_rtol, _node_first_moduli=True)
    return res


def _given_sigma0(sigma_0, B, dtype, device):
    """Validate the ``sigma_0`` argument; ``None`` for the "min" rule, else a (B,) tensor."""
    if isinstance(sigma_0, str):
        if sigma_0 != "min":
            raise ValueError(f"sigma_0: expected 'min' or a value in mN/m, got {sigma_0!r}")
        return None
    s0 = torch.as_tensor(sigma_0, dtype=dtype, device=device)
    s0 = s0.expand(B) if s0.ndim == 0 else s0
    if tuple(s0.shape) != (B,):
        raise ValueError(f"sigma_0: expected a scalar or shape {(B,)}, got "
                         f"{tuple(s0.shape)}")
    return s0


def _shared_fast(g, T, lam_rows, mu_rows, U_t, sigma_0, jumps, squeeze, factor, midpoints,
                 cache):
    """Moduli shared by the batch: the fused Function of :mod:`cryptinfer.msm.fused`."""
    T2 = T.unsqueeze(0) if squeeze else T
    B = T2.shape[0]
    s0_given = _given_sigma0(sigma_0, B, T.dtype, T.device)
    need_graph = torch.is_grad_enabled() and (lam_rows.requires_grad or mu_rows.requires_grad)
    coefs = cache.get("coefs") if cache is not None and not need_graph else None
    if coefs is None:
        coefs = fused.shared_coefficients(g, lam_rows, mu_rows, jumps)
    solver = cache.get("solver") if cache is not None else None
    if solver is None:
        solver = fused.shared_solver(coefs["diag"], coefs["off"], cr=factor)
    u, srr, stt, srrm, sttm, s0, node = fused.shared_forward(
        T2, U_t, s0_given, coefs, solver, midpoints)
    if not bool(torch.isfinite(u[1].detach()).all()):
        _as_rows(T, g.r.shape[0], T.dtype, T.device)        # raises on NaN/inf in T_r
        if not bool(torch.isfinite(U_t).all()):
            raise ValueError("U: contains NaN or inf")
    if s0_given is not None:
        s0 = s0_given

    def tr(x):
        if x is None:
            return None
        y = x.transpose(0, 1)
        return y[0] if squeeze else y

    return MSMResult(
        r=g.r, r_mid=g.m[:, 0], u=tr(u), sigma_rr=tr(srr), sigma_tt=tr(stt),
        sigma_rr_mid=tr(srrm) if midpoints else None,
        sigma_tt_mid=tr(sttm) if midpoints else None,
        sigma_0=s0[0] if squeeze else s0, sigma_0_node=node[0] if squeeze else node)


def msm_solve(r, T_r, lam, mu, U=0.0, sigma_0="min", T_sd=None, *, n_gauss: int = 2,
              jump_rtol: float = 0.25, factor=None, midpoints: bool = True,
              _cache: dict | None = None) -> MSMResult:
    """Axisymmetric monolayer stress microscopy for a batch of radial traction profiles.

    Parameters
    ----------
    r : Tensor (M,)
        Radial nodes in um, ``r[0] = 0``, strictly increasing, ``M >= 3``.
    T_r : Tensor (M,) or (B, M)
        Radial traction at the nodes, kPa, exerted by the cells on the substrate, positive
        along +e_r (eq. (8)). Its dtype and device set those of the computation.
    lam, mu : float or Tensor (M-1,) or (B, M-1)
        Lamé moduli per element (2D, mN/m), element ``e = [r_e, r_{e+1}]``. Use
        :func:`cryptinfer.msm.element_moduli` to build a crypt/outside step with a node on the
        crypt radius (per-element values are required for a step to converge).
    U : float or Tensor () or (B,)
        Far boundary value ``u(r[-1]) = U`` in um (only sets the uniform tension).
    sigma_0 : "min" or float or Tensor (B,)
        "min" (default): ``sigma_0 = -min_nodes sigma_rr`` so the minimum radial tension is
        zero (note, after eq. (12)); otherwise the value (mN/m) added to both tensions.
    T_sd : Tensor (M,) or (B, M), optional
        Standard deviation of ``T_r`` per node (kPa, independent nodes); propagated exactly
        (``G S G^T``) to ``sigma_rr_sd``, ``sigma_tt_sd``. With ``sigma_0="min"`` the argmin
        node is held fixed (the map is then affine; see :func:`propagate_sd`).
    n_gauss : int
        Gauss points per element for the ``1/r`` term (default 2).
    jump_rtol : float
        Relative modulus difference between neighbouring elements above which a node is
        treated as a material interface in the nodal stress recovery.
    factor : TridiagFactor, optional
        Cached factorisation of the reduced stiffness (see :class:`MSMLayer`).
    midpoints : bool
        Compute ``sigma_rr_mid``, ``sigma_tt_mid`` (default). ``False`` skips them (they are
        then ``None``; saves two of the five (M, B) outputs with shared moduli).

    Returns
    -------
    MSMResult
        Differentiable w.r.t. ``T_r``, ``lam``, ``mu``, ``U`` (and a given ``sigma_0``).
    """
    if not torch.is_tensor(T_r):
        T_r = torch.as_tensor(T_r, dtype=torch.float64)
    dtype, device = T_r.dtype, T_r.device
    if not dtype.is_floating_point:
        raise ValueError(f"T_r: expected a floating dtype, got {dtype}")
    r = torch.as_tensor(r, dtype=dtype, device=device)
    g = fem.geometry(r, n_gauss)
    M = r.shape[0]
    lam_rows, mu_rows = prepare_moduli(lam, mu, M - 1, dtype, device)
    shared = lam_rows.shape[1] == 1
    # shared moduli: the finiteness of T_r is checked on the solution instead (a non-finite
    # traction makes its whole column of u non-finite), which saves a pass over T_r
    T = _as_rows(T_r, M, dtype, device, check_finite=not shared)
    squeeze = T.ndim == 1
    n_prof = 1 if squeeze else T.shape[0]
    if lam_rows.shape[1] > 1 and lam_rows.shape[1] != n_prof:
        raise ValueError(f"lam/mu: per-profile moduli have B = {lam_rows.shape[1]} rows but "
                         f"T_r has B = {n_prof} profiles")
    U_t = torch.as_tensor(U, dtype=dtype, device=device)
    if U_t.ndim > 1 or (U_t.ndim == 1 and U_t.shape[0] not in (1, n_prof)):
        raise ValueError(f"U: expected a scalar or shape (B,), got {tuple(U_t.shape)}")
    if _cache is not None and "jumps" in _cache:
        jumps = _cache["jumps"]
    else:
        jumps = fem.material_jumps(lam_rows, mu_rows, jump_rtol)
        jumps = jumps if bool(jumps.any()) else None
    options = {"n_nodes": M, "r_max_um": float(r[-1]), "n_profiles": int(n_prof),
               "U_um": U_t.tolist(), "sigma_0_rule": sigma_0 if isinstance(sigma_0, str)
               else "given", "n_gauss": int(n_gauss), "jump_rtol": float(jump_rtol),
               "material_jump_nodes": [] if jumps is None else
               sorted({int(i) + 1 for i in torch.nonzero(jumps)[:, 0].tolist()}),
               "moduli_shared": lam_rows.shape[1] == 1, "dtype": str(dtype).split(".")[-1],
               "device": str(device), "propagated_sd": T_sd is not None,
               "units": {"r": "um", "T_r": "kPa", "sigma": "mN/m", "u": "um",
                         "lam_mu": "mN/m"},
               "sign_convention": SIGN_CONVENTION}
    if shared:
        res = _shared_fast(g, T, lam_rows, mu_rows, U_t, sigma_0, jumps, squeeze, factor,
                           midpoints, _cache)
        res.options = options
        return _add_sd(res, g, T, sigma_0, T_sd, lam_rows, mu_rows, jump_rtol)
    t_rows = T.unsqueeze(1) if squeeze else T.transpose(0, 1).contiguous()
    out = fem.solve_rows(g, t_rows, lam_rows, mu_rows, U_t, jumps, factor)
    res = _finish(g, out, T, U_t, sigma_0, squeeze, options, T_sd, lam_rows, mu_rows,
                  jump_rtol)
    if not midpoints:
        res.sigma_rr_mid = res.sigma_tt_mid = None
    return res


class MSMLayer(nn.Module):
    """``nn.Module`` wrapper of :func:`msm_solve` with a cached factorisation.

    Parameters
    ----------
    r : Tensor (M,)
        Radial grid in um (registered as a buffer).
    lam, mu : float or Tensor (M-1,) or (B, M-1)
        Lamé moduli per element (mN/m); stored as buffers, or as ``nn.Parameter`` when
        ``learnable=True``.
    sigma_0 : "min" or float
        Default rule for ``sigma_0`` (can be overridden per call).
    learnable : bool
        Register ``lam`` and ``mu`` as parameters.
    n_gauss, jump_rtol : see :func:`msm_solve`.

    Notes
    -----
    When the moduli are shared by the batch (shape (M-1,)), the cyclic-reduction
    factorisation of ``K`` is computed once and reused by every forward and backward call
    until ``lam``/``mu`` change (tracked by tensor version counter, dtype and device), so a
    forward costs one load assembly, one triangular sweep pair and the stress recovery.
    Gradients w.r.t. ``lam``, ``mu`` still flow (the factorisation is only used for solves).
    Passing ``lam``/``mu`` to :meth:`forward` overrides the stored moduli (no caching).
    """

    def __init__(self, r, lam=None, mu=None, *, lam_mu_ratio: float = 10.0,
                 sigma_0="min", learnable: bool = False, n_gauss: int = 2,
                 jump_rtol: float = 0.25):
        super().__init__()
        r = torch.as_tensor(r, dtype=torch.get_default_dtype() if not torch.is_tensor(r)
                            else r.dtype)
        fem.check_grid(r)
        n_el = r.shape[0] - 1
        mu_t = torch.as_tensor(1.0 if mu is None else mu, dtype=r.dtype)
        mu_t = mu_t.expand(n_el).clone() if mu_t.ndim == 0 else mu_t.clone()
        lam_t = (lam_mu_ratio * mu_t).clone() if lam is None else torch.as_tensor(
            lam, dtype=r.dtype)
        lam_t = lam_t.expand(n_el).clone() if lam_t.ndim == 0 else lam_t.clone()
        self.register_buffer("r", r)
        if learnable:
            self.lam = nn.Parameter(lam_t)
            self.mu = nn.Parameter(mu_t)
        else:
            self.register_buffer("lam", lam_t)
            self.register_buffer("mu", mu_t)
        self.sigma_0 = sigma_0
        self.n_gauss = int(n_gauss)
        self.jump_rtol = float(jump_rtol)
        self._cache_key = None
        self._factor = None
        self._shared = None

    def _factor_for(self, dtype, device):
        if self.lam.ndim != 1:
            return None
        key = (self.lam._version, self.mu._version, self.lam.data_ptr(), self.mu.data_ptr(),
               self.r._version, dtype, device)
        if key != self._cache_key:
            with torch.no_grad():
                g = fem.geometry(self.r.to(dtype=dtype, device=device), self.n_gauss)
                lam_rows, mu_rows = prepare_moduli(self.lam, self.mu, self.r.shape[0] - 1,
                                                   dtype, device)
                jumps = fem.material_jumps(lam_rows, mu_rows, self.jump_rtol)
                jumps = jumps if bool(jumps.any()) else None
                coefs = fused.shared_coefficients(g, lam_rows, mu_rows, jumps)
                self._factor = tridiag_factor_rows(coefs["diag"].unsqueeze(1),
                                                   coefs["off"].unsqueeze(1))
                self._shared = {"coefs": coefs, "jumps": jumps, "solver": fused.shared_solver(
                    coefs["diag"], coefs["off"], cr=self._factor)}
            self._cache_key = key
            log.debug("MSMLayer: refactorised K (M=%d, %s)", self.r.shape[0], dtype)
        return self._factor

    def forward(self, T_r, U=0.0, sigma_0=None, T_sd=None, lam=None, mu=None, *,
                midpoints: bool = True) -> MSMResult:
        """Run :func:`msm_solve` on ``T_r`` (M,) or (B, M) kPa; returns :class:`MSMResult`.

        ``midpoints=False`` skips the midpoint tensions (``sigma_*_mid`` are then ``None``).
        """
        T_r = torch.as_tensor(T_r)
        cache = None
        if lam is None and mu is None:
            lam_, mu_ = self.lam, self.mu
            factor = self._factor_for(T_r.dtype, T_r.device)
            cache = self._shared if factor is not None else None
        else:
            lam_ = self.lam if lam is None else lam
            mu_ = self.mu if mu is None else mu
            factor = None
        return msm_solve(self.r, T_r, lam_, mu_, U=U,
                         sigma_0=self.sigma_0 if sigma_0 is None else sigma_0, T_sd=T_sd,
                         n_gauss=self.n_gauss, jump_rtol=self.jump_rtol, factor=factor,
                         midpoints=midpoints, _cache=cache)

    def extra_repr(self) -> str:
        return (f"M={self.r.shape[0]}, R_out={float(self.r[-1]):.4g} um, "
                f"sigma_0={self.sigma_0!r}, n_gauss={self.n_gauss}")
