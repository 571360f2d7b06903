"""What the tissue does to the gel: interface tractions, indentation, force balance.

Sign conventions (units: um, nN, kPa)
-------------------------------------
``grad_g = dW_gel/dx`` (N, 3) at the joint equilibrium. The force the tissue exerts on the
gel at interface node ``i`` is the load the gel carries there, ``f_i = grad_g[i]`` (nN): the
gel node is in equilibrium between ``f_i`` and its elastic force ``-grad_g[i]``. (It is not
``-dW_tissue/dx_i`` node by node: at a basal cell vertex the tissue's slaved lateral nodes
pass their forces to the vertex through the parametrisation, so only the reduced
equilibrium ``B^T (grad_t + grad_g) = 0`` holds; :func:`gel_force_balance` reports the
node-wise difference as ``coupling_residual``.) With the lumped area ``A_i`` of the
*deformed* interface (one third of the adjacent top triangles) and ``n_i`` the area-weighted
unit normal of the deformed gel surface, pointing out of the gel (``+z`` when flat):

* traction vector ``t_i = f_i / A_i`` (kPa);
* normal traction ``t_n = -t_i . n_i``, **positive when the tissue pushes into the gel**
  (the rigid-substrate convention);
* tangential part ``t_i - (t_i . n_i) n_i``, and its **radial** component
  ``t_r = (...) . e_r`` with ``e_r`` the horizontal unit vector away from the crypt axis:
  **positive when the tissue pulls the gel surface outward**;
* indentation ``u_z = z_i - Z_i`` of the interface nodes, negative where the gel is pushed down;
  the indentation depth is ``-min u_z``.
"""
from __future__ import annotations

import numpy as np
import torch

from ..geometry import triangle_cross
from ..traction import gaussian_filter_nodes, lumped_areas
from .mesh import GelMesh

__all__ = ["interface_tractions", "gel_force_balance"]


def _t(a, like):
    return torch.tensor(np.asarray(a), device=like.device)


def interface_tractions(grad_g: torch.Tensor, x: torch.Tensor, gel: GelMesh, centre=(0.0, 0.0),
                        filter_width: float | None = None, on_support=None) -> dict:
    """Tractions the tissue exerts on the gel at the interface nodes (see the module docstring).

    Parameters
    ----------
    grad_g : (N, 3) gradient of the gel energy at the joint equilibrium (nN).
    x : (N, 3) joint equilibrium positions (um).
    gel : the gel mesh (its ``top_nodes``, ``top_tri`` and reference ``X``).
    centre : (2,) crypt axis in the plane (um).
    filter_width : Gaussian filter width (um); adds ``*_filtered`` fields.
    on_support : (N,) bool, interface nodes held by a support (the tissue's fixed boundary):
        the tissue's force there goes to the support, not the gel, so they get zero weight
        in the filters and in ``weight`` (use it for profiles); their raw values are kept.

    Returns
    -------
    dict of tensors over the interface nodes ``nodes`` (Nc,) in ``gel.top_nodes`` order:
    ``points`` (Nc, 2) reference in-plane positions, ``area`` (Nc,) um^2, ``normal`` (Nc, 3),
    ``force`` (Nc, 3) nN, ``traction`` (Nc, 3) kPa, ``normal_traction``, ``radial_traction``,
    ``azimuthal_traction`` (Nc,) kPa, ``displacement`` (Nc, 3) um, ``indentation`` (Nc,)
    um (``u_z``), ``weight`` (Nc,) um^2 (``area``, zero on supports), and the filtered
    normal and radial tractions and indentation if asked.
    """
    if grad_g.shape != x.shape or x.shape[0] != gel.n_nodes:
        raise ValueError(f"grad_g and x must both have shape ({gel.n_nodes}, 3), got "
                         f"{tuple(grad_g.shape)} and {tuple(x.shape)}")
    nodes = _t(gel.top_nodes, x).to(torch.int64)
    tri = _t(gel.top_tri, x).to(torch.int64)
    X = torch.tensor(np.asarray(gel.X), dtype=x.dtype, device=x.device)
    with torch.no_grad():
        x = x.detach()
        c = triangle_cross(x, tri)
        c = c * torch.sign(c[:, 2:3])  # out of the gel (+z); the winding of top_tri is arbitrary
        nsum = torch.zeros_like(x).index_add(0, tri.reshape(-1), c.repeat_interleave(3, 0))
        n = nsum[nodes] / torch.linalg.vector_norm(nsum[nodes], dim=-1, keepdim=True)
        A = lumped_areas(x, tri)[nodes]
        f = grad_g.detach()[nodes]
        t = f / A[:, None]
        tn = (t * n).sum(-1)
        tang = t - tn[:, None] * n
        P = X[nodes, :2] - torch.as_tensor(centre, dtype=x.dtype, device=x.device)
        r = torch.linalg.vector_norm(P, dim=-1)
        er = torch.where(r[:, None] > 1e-12 * max(1.0, float(r.max())), P / r.clamp_min(1e-300)[:, None],
                         torch.zeros_like(P))
        et = torch.stack([-er[:, 1], er[:, 0]], -1)
        u = x[nodes] - X[nodes]
        out = {"nodes": nodes, "points": X[nodes, :2], "area": A, "normal": n, "force": f, "traction": t,
               "normal_traction": -tn, "radial_traction": (tang[:, :2] * er).sum(-1),
               "azimuthal_traction": (tang[:, :2] * et).sum(-1), "displacement": u, "indentation": u[:, 2]}
        wgt = A.clone()
        if on_support is not None:
            sup = torch.as_tensor(np.asarray(on_support, dtype=bool), device=x.device)[nodes]
            wgt = torch.where(sup, torch.zeros_like(A), A)
        out["weight"] = wgt
        if filter_width is not None:
            for k in ("normal_traction", "radial_traction", "indentation"):
                out[k + "_filtered"] = gaussian_filter_nodes(out["points"], out[k], wgt, filter_width)
    return out


def gel_force_balance(grad_g: torch.Tensor, gel: GelMesh, dofs, grad_t: torch.Tensor | None = None) -> dict:
    """The tissue's load on the gel against the reactions of the gel's supports (nN).

    ``grad_g`` (N, 3): gradient of the gel energy at equilibrium; ``dofs``: the joint
    :class:`~cryptinfer.solver.dofs.DofMap`. The gel body is loaded by the tissue at the
    free interface DOFs (``f = grad_g``, see the module docstring) and by its supports at the
    held DOFs of gel nodes (reaction ``grad_g``: the force that holds the node against the
    gel). Their sum is minus the gel's own unbalanced force on its free interior DOFs.
    Returns ``interface`` (3,), ``supports`` (3,), ``residual = interface + supports`` (3,),
    ``relative = |residual| / (sum |interface terms| + sum |support terms|)`` and, with
    ``grad_t`` (the tissue energy's gradient), ``coupling_residual``: max over free interface
    DOFs of ``|grad_t + grad_g|`` relative to max ``|grad_g|`` there (zero at nodes with
    their own coordinates; the slaved nodes' share at cell vertices; at the nodes of a
    radially sliding rim, ``dofs.radial``, without the azimuthal part, which the rim's
    constraint holds).
    """
    N = gel.n_nodes
    dev = grad_g.device
    free = torch.as_tensor(dofs.dof_to_free >= 0, device=dev).reshape(N, 3)
    gel_nodes = torch.zeros(N, dtype=torch.bool, device=dev)
    gel_nodes[_t(gel.gel_nodes, grad_g)] = True
    top = torch.zeros_like(gel_nodes)
    top[_t(gel.top_nodes, grad_g)] = True
    with torch.no_grad():
        m_i = top[:, None] & free
        fi = torch.where(m_i, grad_g, torch.zeros_like(grad_g))
        fs = torch.where(gel_nodes[:, None] & ~free, grad_g, torch.zeros_like(grad_g))
        res = fi.sum(0) + fs.sum(0)
        scale = fi.abs().sum() + fs.abs().sum()
        out = {"interface": fi.sum(0), "supports": fs.sum(0), "residual": res, "scale": scale,
               "relative": torch.linalg.vector_norm(res) / scale if float(scale) > 0 else torch.zeros_like(scale)}
        if grad_t is not None:
            d = torch.where(m_i, grad_t + grad_g, torch.zeros_like(grad_g))
            rad = getattr(dofs, "radial", None)
            if rad is not None and rad.any():   # a radially sliding rim: its azimuthal reaction is the constraint's
                i = torch.as_tensor(np.nonzero(rad)[0], device=dev)
                er = _t(np.asarray(gel.X)[np.nonzero(rad)[0], :2], grad_g)
                er = er / torch.linalg.vector_norm(er, dim=1, keepdim=True)
                et = torch.stack([-er[:, 1], er[:, 0]], 1)
                dt = (d[i, :2] * et).sum(1, keepdim=True)
                d[i, :2] = d[i, :2] - dt * et
            d = d.abs().max()
            out["coupling_residual"] = d / fi.abs().max().clamp_min(torch.finfo(grad_g.dtype).tiny)
    return out
