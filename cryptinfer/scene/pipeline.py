"""The typed pipeline of a scene: ``build`` -> ``solve`` -> ``observe`` (no files written).

* :func:`build` -- what the scene calls for, before any relax: the monolayer (um), the tension
  pattern, the model with only the terms the effects ask for, its parameters, the relax
  options, and the pre-run checks (size estimate, Neumann margin, margin tension, pattern
  clearance), logged;
* :func:`solve` -- the equilibrium: on a rigid substrate one relax (or coarse-to-fine
  continuation); on a gel the rigid-substrate start, the gel block and the joint relax;
* :func:`observe` -- what instruments measure at that equilibrium: normal tractions, their
  filtered field and radial profile, the force balance; on a gel the interface tractions,
  the indentation and the gel's force balance.

:func:`simulate` composes the three and returns a :class:`Simulation` (what
:func:`cryptinfer.scene.run.run_scene`, the fits and the experiments read). The solver's
own state (regulariser, multipliers) stays in the relax; :class:`Built` holds the physical
parameters only.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from ..gel import TissueOnGel
from ..gel.interface import gel_force_balance, interface_tractions
from ..mesh import FACE_KIND_NAMES, hex_monolayer, voronoi_monolayer
from ..model import CONSTRICTED_FACE, VertexModel, constricted_faces
from ..solver import RelaxOptions, dof_areas, relax, relax_coarse_to_fine
from ..solver.newton_cg import NewtonOptions
from ..traction import force_balance, normal_traction, radial_profile
from .config import Scene
from .profiles import margin_tension, neumann_margin, pattern_clearance, scene_profile, tension_pattern

__all__ = ["Built", "Solved", "Simulation", "build", "solve", "observe", "simulate", "from_positions", "estimate_size", "MAX_MEMORY_GB",
           "build_monolayer_from_scene", "relax_options", "FLOAT32_TRACTION_FLOOR"]

#: The residual traction float32 resolves, per refinement and unit of ``gamma_max / cell width``
#: (kPa for mN/m and um): the floor is about ``FLOAT32_TRACTION_FLOOR * n * gamma_max / width``
#: (round-off of nodal forces ~ eps * gamma * width / n over areas ~ (width / n)^2;
#: the constant is measured in docs/accuracy.md). A float32 scene with a tighter
#: ``traction_tol_kPa`` is refused before it is built.
FLOAT32_TRACTION_FLOOR = 0.04

log = logging.getLogger("cryptinfer.scene.run")   # the run's log: one logger for a scene's pre-run checks and relax


def relax_options(scene: Scene) -> RelaxOptions:
    """The :class:`~cryptinfer.solver.RelaxOptions` of ``scene``'s ``[solver]`` section: the
    traction rule (``traction_tol_kPa``, kPa = nN/um^2) or, with ``gtol``, the relative one;
    ``gamma_ref = gamma_max``, ``width = cell_width_um`` and the preconditioner (``"auto"``:
    ``"amg"`` on a gel, ``"lu"`` on the rigid substrate)."""
    s = scene.solver
    precond = s.precond if s.precond != "auto" else ("lu" if scene.substrate.kind == "rigid" else "amg")
    return RelaxOptions(gtol=1e-8 if s.gtol is None else s.gtol, traction_tol=s.traction_tol_kPa, xtol=s.xtol,
                        max_outer=s.max_outer, gamma_ref=scene.tension.gamma_max_mN_per_m,
                        width=scene.tissue.cell_width_um, newton=NewtonOptions(precond=precond))


def build_monolayer_from_scene(scene: Scene):
    """The scene's monolayer, lengths in micrometres."""
    t = scene.tissue
    if t.tessellation == "voronoi":
        return voronoi_monolayer(t.rings, width=t.cell_width_um, height=t.cell_height_um, n=t.refinement,
                                 jitter=t.voronoi_jitter, seed=t.seed)
    return hex_monolayer(t.rings, width=t.cell_width_um, height=t.cell_height_um, n=t.refinement)


@dataclass
class Built:
    """A scene built for a relax: ``mono`` (um), ``model`` (the tissue's energy terms),
    ``params`` (its physical parameters: tensions nN/um, volume stiffness, ...), ``options``
    (:class:`~cryptinfer.solver.RelaxOptions`), ``gamma`` (F, 2) tensions (mN/m) and the
    pre-run checks ``neumann`` (:func:`~.profiles.neumann_margin`) and ``margin_tension``."""

    scene: Scene
    mono: object
    model: VertexModel
    params: dict
    options: RelaxOptions
    gamma: torch.Tensor
    neumann: dict
    margin_tension: dict
    kappa_phys: float


@dataclass(frozen=True)
class Simulation:
    """What :func:`observe` (and :func:`simulate`) return: the build's records, the
    equilibrium, and what instruments measure at it.

    From the build: ``scene``, ``mono`` (um), ``model``, ``gamma`` (F, 2) tensions (mN/m),
    ``neumann`` and ``margin_tension`` (the pre-run checks), ``kappa_phys``.
    The equilibrium: ``result`` (the relax's ``OptimizeResult``: ``x`` (N, 3) um, ``params``,
    ``success``, ``message``, counters) and ``grad`` (N, 3) nN, ``dW/dx`` of the tissue's
    energy at ``result.x``.
    Measured: ``traction`` (:func:`~cryptinfer.traction.normal_traction`'s arrays; kPa,
    positive where the tissue pushes into the substrate), ``profile`` (its filtered field's
    radial profile, :func:`~cryptinfer.traction.radial_profile`) and ``balance`` (force
    balance).
    On a gel (``coupled`` is not None): ``coupled`` (:class:`~cryptinfer.gel.TissueOnGel`),
    ``gel_params``, ``interface`` (:func:`~cryptinfer.gel.interface.interface_tractions`),
    ``rigid_start`` (the rigid-substrate relax it started from, or None),
    ``radial_profile`` and ``indentation_profile`` (radial profiles of the filtered radial
    traction, kPa, and of the indentation, um, negative into the gel).
    ``cut``: a laser cut's :class:`~cryptinfer.cuts.Recoil`, when the scene's run made one
    (:meth:`with_cut`).
    """

    scene: Scene
    mono: object
    model: VertexModel
    gamma: torch.Tensor
    neumann: dict
    margin_tension: dict
    kappa_phys: float
    result: object
    grad: torch.Tensor
    traction: dict
    profile: dict
    balance: dict
    coupled: TissueOnGel | None = None
    gel_params: dict | None = None
    interface: dict | None = None
    rigid_start: object = None
    radial_profile: dict | None = None
    indentation_profile: dict | None = None
    cut: object = None

    def with_cut(self, cut) -> "Simulation":
        """This simulation with the cut's result ``cut`` recorded."""
        return replace(self, cut=cut)


@dataclass
class Solved:
    """An equilibrium of a :class:`Built` scene: ``result`` (the relax's ``OptimizeResult``,
    ``x`` (N, 3) um); on a gel ``coupled`` (:class:`~cryptinfer.gel.TissueOnGel`),
    ``gel_params`` and ``rigid_start`` (the rigid-substrate relax it started from, or None)."""

    built: Built
    result: object
    coupled: TissueOnGel | None = None
    gel_params: dict | None = None
    rigid_start: object = None
    dofs: object = field(default=None, repr=False)

    @property
    def x(self) -> torch.Tensor:
        return self.result.x


#: the largest estimated memory (GB, :func:`estimate_size`) of a scene built without
#: ``allow_large`` (``--allow-large``)
MAX_MEMORY_GB = 8.0


def estimate_size(scene: Scene) -> dict:
    """What the scene will build, before building it: ``cells``, ``triangles`` (about ``19
    n^2`` per cell at refinement ``n``), gel ``tetrahedra`` (three per basal triangle and
    layer) and ``memory_GB``, the peak resident memory of a float64 run: 0.35 GB for the
    interpreter and libraries, 10 kB per triangle and 30 kB per tetrahedron (fitted to the
    runs of docs/accuracy.md: 0.73 GB at 38 000 triangles, 2.6 GB at 73 000 tetrahedra)."""
    t = scene.tissue
    cells = 3 * t.rings * (t.rings + 1) + 1
    tri = int(19 * cells * t.refinement**2)
    tets = 0
    if scene.substrate.kind == "neo-hookean":
        tets = int(3 * 6 * cells * t.refinement**2 * scene.substrate.layers)
    return {"cells": cells, "triangles": tri, "tetrahedra": tets, "memory_GB": 0.35 + 1e-5 * tri + 3e-5 * tets}


def json_equal(a, b) -> bool:
    """``a == b`` for JSON-like scene values (tuples and lists alike, floats to 1e-12)."""
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(json_equal(u, v) for u, v in zip(a, b))
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        return abs(float(a) - float(b)) <= 1e-12 * max(1.0, abs(float(a)))
    return a == b


def build(scene: Scene, device=None, profile=None, allow_large: bool = False) -> Built:
    """Build what ``scene`` calls for (module docstring); no relax.

    ``profile``: the scene's tension profile if already read (:func:`~.profiles.scene_profile`).
    A scene whose estimated memory (:func:`estimate_size`) exceeds :data:`MAX_MEMORY_GB` is
    refused (``SceneError``) before anything is built, unless ``allow_large``.
    """
    dtype = {"float64": torch.float64, "float32": torch.float32}[scene.solver.dtype]
    w, gmax = scene.tissue.cell_width_um, scene.tension.gamma_max_mN_per_m
    sol = scene.solver
    if dtype == torch.float32:
        from .config import SceneError
        floor = FLOAT32_TRACTION_FLOOR * scene.tissue.refinement * gmax / w
        if sol.traction_tol_kPa is not None and sol.traction_tol_kPa < floor:
            given = "solver.traction_tol_kPa" in scene.explicit
            raise SceneError(f"{scene.source}: [solver] traction_tol_kPa = {sol.traction_tol_kPa:g}"
                             f"{'' if given else ' (of the ' + repr(sol.preset) + ' preset)'} is below what "
                             f"float32 resolves at refinement {scene.tissue.refinement} (about {floor:.2g} kPa, "
                             f"docs/accuracy.md): the solve would stall; use dtype = 'float64' or a tolerance "
                             f">= {floor:.2g}")
        if sol.gtol is not None and sol.gtol < 1e-5:
            log.warning("float32 with gtol = %g: the gradient's round-off floor is about 1e-5 of the force scale, "
                        "expect a stall; use gtol = xtol = 1e-4 and effects.volume = 'augmented'", sol.gtol)
    size = estimate_size(scene)
    log.info("size estimate: %d cells, %d triangles, %d gel tetrahedra, about %.2g GB", size["cells"],
             size["triangles"], size["tetrahedra"], size["memory_GB"])
    if size["memory_GB"] > MAX_MEMORY_GB and not allow_large:
        from .config import SceneError
        raise SceneError(f"{scene.source}: the scene would build about {size['triangles']:,} triangles and "
                         f"{size['tetrahedra']:,} tetrahedra and need about {size['memory_GB']:.2g} GB, more than the "
                         f"{MAX_MEMORY_GB:g} GB a run builds without --allow-large ([tissue] rings = "
                         f"{scene.tissue.rings}, refinement = {scene.tissue.refinement})")
    mono = build_monolayer_from_scene(scene)
    log.info("%s", mono.summary())
    gamma = tension_pattern(mono, scene, profile=profile, dtype=dtype, device=device) * gmax
    margin = neumann_margin(mono, gamma / gmax)
    if margin["min_margin"] < 0:
        log.warning("the tension pattern violates the Neumann triangle inequality at %s junction of cells %s "
                    "(margin %.3g gamma_max): no regular equilibrium exists there, expect a collapse report",
                    margin["kind"], margin["cells"], margin["min_margin"])
    mt = margin_tension(scene, profile)
    log.info("margin (far-field) in-plane tension dE/dA = %.3g gamma_max (0 = stress-free at cell height %.3g um; "
             "this scene: %.3g um)", mt["tension"], mt["stress_free_height_um"], scene.tissue.cell_height_um)
    if abs(mt["tension"]) > 0.1 * (mt["apical"] + mt["basal"]) and scene.substrate.rim != "elastic":
        log.warning("the margin is %s in its reference shape (dE/dA = %.3g gamma_max): the held rim %s it, and the "
                    "crypt's tractions then depend on the patch size (docs/robustness.md); a stress-free margin needs "
                    "cell_height_um = %.3g or lateral = %.3g, or use rim = 'elastic'", "compressed" if mt["tension"] < 0 else "stretched",
                    mt["tension"], "holds" if mt["tension"] < 0 else "pulls", mt["stress_free_height_um"],
                    (mt["apical"] + mt["basal"]) * scene.tissue.cell_width_um / (2 * scene.tissue.cell_height_um))
    prof = profile if profile is not None else scene_profile(scene)
    r_end = getattr(prof, "radius", None)
    reach = float(np.hypot(*np.asarray(mono.cell_centres).T).max()) / w   # outermost cell centres, cell widths
    if r_end is not None and float(r_end[-1]) < reach:
        log.warning("the measured profile %s ends at r = %.3g cell widths, inside the patch (outermost cell centres "
                    "at about %.3g): its last values are held constant beyond its end", prof.source,
                    float(r_end[-1]), reach)
    clear = pattern_clearance(scene, mono)
    if not clear["ok"]:
        log.warning("the %s (radius %.3g cell widths) lies within %g cell rows of the rim (outermost cell centres at "
                    "%.3g cell widths): the outermost cells %s may lose a junction against the rim, a T1 the fixed "
                    "topology cannot make (docs/robustness.md); use more rings%s", clear["feature"], clear["reach"],
                    clear["rows"], clear["patch"], clear["rim_cells"],
                    " or rim = 'rollers'" if scene.substrate.rim == "elastic" else "")
    eff, sub = scene.effects, scene.substrate
    elastic = sub.rim == "elastic"
    model = VertexModel(mono, line_tension=eff.line_tension, volume=eff.volume, elastic_rim=elastic, device=device,
                        dtype=dtype)
    kappa = eff.kappa * gmax / w**4
    rim_kw = {}
    if elastic:
        from .profiles import rim_margin
        from .surroundings import margin_shear_modulus
        rm = rim_margin(scene, mono, profile)
        tens = (rm["apical"], rm["basal"], rm["lateral"])
        mu = margin_shear_modulus(scene, profile, tensions=tens)
        if not mu > 0:
            from .config import SceneError
            raise SceneError(f"{scene.source}: [substrate] rim = 'elastic': the margin's shear modulus is {mu:.3g} "
                             f"gamma_max (the uniform margin is unstable under shear, dE/dA = {rm['tension']:.3g}): "
                             f"no elastic surroundings hold it; use rim = 'rollers' or a stress-free margin")
        rim_kw = {"rim_shear_modulus": mu * gmax, "rim_tensions": tuple(v * gmax for v in tens)}
        log.info("elastic rim: the margin beyond the rim (radius %.3g cell widths) has tensions apical %.3g, basal "
                 "%.3g, lateral %.3g gamma_max, in-plane tension %.3g and shear modulus %.4g gamma_max",
                 rm["radius"], *tens, rm["tension"], mu)
    params = model.params(gamma, kappa=kappa, line_tension=eff.line_tension_value * gmax * w if eff.line_tension else None,
                          **rim_kw)
    opts = relax_options(scene)
    return Built(scene=scene, mono=mono, model=model, params=params, options=opts, gamma=gamma, neumann=margin,
                 margin_tension=mt, kappa_phys=kappa)


def solve(built: Built, callback=None, rigid_start=None) -> Solved:
    """Relax a built scene to its equilibrium.

    ``callback``: called after every outer step with :func:`~cryptinfer.solver.relax`'s dict
    (the step's history entry and ``x``, the positions of the model that step relaxed: a
    coarse level's under continuation, the joint tissue-gel model's in a gel solve).
    ``rigid_start``: for a gel scene
    with ``start = "rigid"``, an already converged rigid-substrate result of the same tissue
    and tensions, used instead of relaxing it again.
    """
    sub = built.scene.substrate
    if sub.kind != "neo-hookean":
        res = _relax_rigid(built.model, built.params, built.options, built.scene.solver.continuation, callback,
                           rim=sub.rim)
        return Solved(built=built, result=res, dofs=built.model.rigid_substrate_dofs(rim=sub.rim))
    rigid = rigid_start
    scene, mono, model, params, opts = built.scene, built.mono, built.model, built.params, built.options
    sub = scene.substrate
    x_start = None
    if sub.start != "rigid":
        rigid = None
    elif rigid is not None:
        if tuple(rigid.x.shape) != (mono.n_nodes, 3):
            raise ValueError(f"rigid_start has {tuple(rigid.x.shape)} positions, the scene's tissue has "
                             f"({mono.n_nodes}, 3): it is not a result of this scene's tissue")
        log.info("start: the given rigid-substrate equilibrium")
    else:
        log.info("start: relaxing on the rigid substrate")
        rigid = _relax_rigid(model, params, opts, scene.solver.continuation, callback, rim=sub.rim)
    if rigid is not None:
        if rigid.success:
            x_start, params = rigid.x, rigid.params  # (with converged volume multipliers, if any)
            warn_constricted_start(mono, rigid.x, scene.tissue.refinement)
        else:
            log.warning("the rigid-substrate start did not converge (%s): the gel starts under the flat monolayer",
                        rigid.message)
    coupled = TissueOnGel(model, thickness=sub.thickness_um, layers=sub.layers, grading=sub.grading,
                          sides=sub.sides, volumetric=sub.volumetric, x_start=x_start, margin=sub.margin_um,
                          rim=gel_rim(sub), isotropic_top=sub.isotropic_top)
    log.info("%s; gel margin %g um beyond the rim, the tissue's rim %s in the joint solve", coupled.gel.summary(),
             sub.margin_um, coupled.rim)
    gparams = coupled.params(params, sub.E_kPa, sub.nu)
    x0 = coupled.x0()
    log.info("relaxing the tissue on the gel (E = %g kPa, nu = %g)", sub.E_kPa, sub.nu)
    jdofs = coupled.dofs()
    res = relax(coupled, gparams, jdofs, x0=x0, options=opts, callback=callback)
    return Solved(built=built, result=res, coupled=coupled, gel_params=gparams, rigid_start=rigid, dofs=jdofs)


#: at refinement 1, an apical or basal face of the rigid-substrate start below this fraction
#: of its reference area is warned about before a gel solve: the default crypt's apex at
#: 2.8%, 2.1% and 1.9% on the rigid substrate (6, 8, 10 rings) kept 0.37% and 0.03% of its
#: area on a 1 kPa gel, and collapsed on 10 rings; at refinement 2 all three converge
#: (docs/robustness.md, "On a gel")
START_CONSTRICTED_FACE = 0.03


def warn_constricted_start(mono, x: torch.Tensor, refinement: int) -> bool:
    """Before a gel solve at refinement 1, log a warning naming the faces of the rigid start
    ``x`` (N, 3) below :data:`START_CONSTRICTED_FACE` of their reference area; True if any.
    A gel lets the crypt indent deeper and constricts them further, and one triangle
    row per face does not resolve a face that small."""
    if refinement != 1:
        return False
    kinds, faces, ratios = constricted_faces(mono, x, below=START_CONSTRICTED_FACE)
    if not len(faces):
        return False
    log.warning("on the rigid substrate faces are already below %g%% of their reference area (%s): on a gel "
                "the crypt indents deeper and constricts them further, and refinement 1 under-resolves them (the "
                "default crypt's apex at 1.9-2.8%% kept at most 0.37%% of its area on 1 kPa, or collapsed); "
                "refinement 2 resolves it (docs/robustness.md)", 100 * START_CONSTRICTED_FACE,
                _faces_text([FACE_KIND_NAMES[k] for k in kinds], mono.face_cells[faces, 0], ratios))
    return True


def _faces_text(kinds, cells, ratios) -> str:
    """"apical face of cell 0 at 0.25%, ..." for face kind names, owning cells and area ratios."""
    return ", ".join(f"{k} face of cell {c} at {100 * r:.2g}%" for k, c, r in zip(kinds, cells, ratios))


def warn_constricted(quality: dict) -> bool:
    """Log a warning naming the apical and basal faces of an equilibrium that are below
    :data:`~cryptinfer.model.CONSTRICTED_FACE` of their reference area (``quality`` as
    :func:`~cryptinfer.model.mesh_quality` returns it); True if there are any."""
    q = quality
    if not q.get("constricted_faces"):
        return False
    log.warning("at the equilibrium faces are below %g%% of their reference area (%s): those cells are close to "
                "leaving that surface, an extrusion the fixed topology cannot make, and the tractions around them "
                "are those of a nearly point-like face (docs/robustness.md)", 100 * CONSTRICTED_FACE,
                _faces_text(q["constricted_face_kinds"], q["constricted_cells"], q["constricted_face_ratios"]))
    return True


def observe(solved: Solved) -> Simulation:
    """What instruments measure at the equilibrium (module docstring), with the build's and
    the solve's records (:class:`Simulation`)."""
    built, res = solved.built, solved.result
    base = dict(scene=built.scene, mono=built.mono, model=built.model, gamma=built.gamma, neumann=built.neumann,
                margin_tension=built.margin_tension, kappa_phys=built.kappa_phys)
    scene, mono, model = built.scene, built.mono, built.model
    w = scene.tissue.cell_width_um
    if res.success:
        warn_constricted(res.quality or {})
    if solved.coupled is None:
        xx = res.x.detach().clone().requires_grad_(True)
        (grad,) = torch.autograd.grad(model.energy(xx, res.params), xx)
        fw = scene.output.traction_filter_width_um or w
        tr = normal_traction(grad, res.x, mono, filter_width=fw, on_support=mono.boundary)
        r_max = float(np.linalg.norm(mono.cell_centres, axis=1).max())
        prof = radial_profile(tr["points"], tr["traction_filtered"], tr["weight"], centre=(0.0, 0.0),
                              bins=scene.output.profile_bins, r_max=r_max, sectors=scene.output.sectors)
        bal = force_balance(grad, mono, mono.boundary)
        return Simulation(**base, result=res, grad=grad, traction=tr, profile=prof, balance=bal)
    coupled, gparams, rigid, jdofs = solved.coupled, solved.gel_params, solved.rigid_start, solved.dofs
    xx = res.x.detach().clone().requires_grad_(True)
    (grad_t,) = torch.autograd.grad(model.energy(xx, res.params), xx)
    (grad_g,) = torch.autograd.grad(coupled.gel_term.energy(xx, gparams), xx)
    fw = scene.output.traction_filter_width_um or w
    on_support = np.zeros(coupled.n_nodes, bool)
    # the rim's basal nodes carry the rim's reaction (clamped) or the vertical balance of its
    # upright walls (sliding), concentrated there: no weight, as on the rigid substrate
    on_support[: mono.n_nodes] = mono.boundary
    itf = interface_tractions(grad_g, res.x, coupled.gel, filter_width=fw, on_support=on_support)
    r_max = float(np.linalg.norm(mono.cell_centres, axis=1).max())
    bins, sectors = scene.output.profile_bins, scene.output.sectors

    def prof_of(key):
        return radial_profile(itf["points"], itf[key], itf["weight"], centre=(0.0, 0.0), bins=bins, r_max=r_max,
                              sectors=sectors)

    # the tissue's basal nodes (the layout of a rigid scene's /traction); a gel margin's own
    # surface nodes are in ``interface`` only
    own = itf["nodes"] < mono.n_nodes
    tr = {"nodes": itf["nodes"][own], "points": itf["points"][own], "force_z": itf["force"][own, 2],
          "area": itf["area"][own], "weight": itf["weight"][own], "traction": itf["normal_traction"][own],
          "traction_filtered": itf["normal_traction_filtered"][own]}
    bal = gel_force_balance(grad_g, coupled.gel, jdofs, grad_t=grad_t)
    return Simulation(**base, result=res, grad=grad_t, traction=tr, profile=prof_of("normal_traction_filtered"),
                balance=bal, coupled=coupled, gel_params=gparams, interface=itf, rigid_start=rigid,
                radial_profile=prof_of("radial_traction_filtered"), indentation_profile=prof_of("indentation"))


#: the scene sections that decide an equilibrium (``[output]``, ``[solver]`` and ``[cut]`` do not)
PHYSICS_SECTIONS = ("tissue", "tension", "substrate", "effects")


def from_positions(built: Built, x, source: str = "<positions>", config: dict | None = None) -> Solved:
    """A rigid-substrate equilibrium read back (e.g. an archive's ``/mesh/final_positions``,
    (N, 3) um) instead of relaxed. ``config``: the resolved scene the positions were computed
    with (an archive's ``/config``); its :data:`PHYSICS_SECTIONS` must equal this scene's.
    The positions must be an equilibrium of this build's model at its stopping tolerance.
    ``ValueError`` naming ``source`` otherwise."""
    from scipy.optimize import OptimizeResult
    scene, model, params = built.scene, built.model, built.params
    if scene.substrate.kind != "rigid":
        raise ValueError(f"{source}: an equilibrium can be read back for a rigid-substrate scene only")
    if scene.effects.volume != "penalty":
        raise ValueError(f"{source}: an equilibrium with effects.volume = {scene.effects.volume!r} cannot be read "
                         f"back (its volume multipliers are not archived); relax it instead")
    if config is not None:
        mine = scene.to_dict()
        diff = [f"[{sec}] {k}" for sec in PHYSICS_SECTIONS for k in mine[sec]
                if json_equal(mine[sec][k], (config.get(sec) or {}).get(k, "<absent>")) is False]
        if diff:
            raise ValueError(f"{source}: the archive was written by another scene: it differs in "
                             + ", ".join(diff[:6]) + ("..." if len(diff) > 6 else ""))
    x = torch.as_tensor(np.asarray(x), dtype=model.dtype, device=model.device)
    if tuple(x.shape) != (model.n_nodes, 3) or not bool(torch.isfinite(x).all()):
        raise ValueError(f"{source}: positions of shape {tuple(x.shape)} (finite) do not fit this scene's tissue "
                         f"({model.n_nodes}, 3)")
    dofs = model.rigid_substrate_dofs(rim=scene.substrate.rim)
    xx = x.detach().clone().requires_grad_(True)
    (g,) = torch.autograd.grad(model.energy(xx, params), xx)
    dk = model.reduced_dofs(x, dofs)
    gr = dk.restrict(g.reshape(-1)).detach()
    gmax = float(gr.abs().max())
    opts = built.options
    if opts.traction_tol is not None:
        measure = float((gr.abs() / dof_areas(model, x, dk)).max())
        tol, unit = 10.0 * opts.traction_tol, "kPa (residual traction)"
    else:
        measure, tol, unit = gmax, 10.0 * opts.gtol * float(params["gamma"].abs().max()) * scene.tissue.cell_width_um, "nN"
    if not measure <= tol:
        raise ValueError(f"{source}: the positions are not an equilibrium of this scene (residual {measure:.3g} "
                         f"{unit} > {tol:.3g}): was it written by another scene?")
    with torch.no_grad():
        V = model.volumes(x)
    res = OptimizeResult(x=x, success=True, status=0, message=f"equilibrium read from {source}", n_outer=0, nit=0,
                         nhvp=0, ncg=0, nfev=0, ngev=0, nprecond=0, grad_max=gmax, history=[], params=params,
                         volumes=V, volume_rel_error=((V - params["V0"]) / params["V0"]).abs(),
                         breakdown=model.energy.breakdown(x, params), quality=model.quality(x, model.x0()),
                         options={}, wall_time=0.0)
    return Solved(built=built, result=res, dofs=dofs)


def simulate(scene: Scene, device=None, callback=None, profile=None, rigid_start=None,
             allow_large: bool = False) -> Simulation:
    """Build, relax and observe the scene (``observe(solve(build(...)))``); no files written.

    Arguments as :func:`build` and :func:`solve`; returns the :class:`Simulation`.
    """
    built = build(scene, device=device, profile=profile, allow_large=allow_large)
    return observe(solve(built, callback=callback, rigid_start=rigid_start))


def gel_rim(sub) -> str:
    """The tissue's rim condition in the joint tissue-gel solve of ``[substrate]`` ``sub``:
    its ``rim`` where the gel has a margin (``margin_um > 0``), clamped where the gel ends
    under the rim (:class:`~cryptinfer.gel.TissueOnGel`)."""
    return sub.rim if sub.margin_um > 0 else "clamped"


def _relax_rigid(model, params, opts: RelaxOptions, levels: int, callback, rim: str = "clamped"):
    """The tissue on the rigid substrate (basal z = 0, sliding; outer rim held by ``rim``):
    a direct relax, or continuation over ``levels`` coarser refinements."""
    if levels:
        return relax_coarse_to_fine(model, params, "rigid", opts, levels=levels, callback=callback, rim=rim)
    return relax(model, params, model.rigid_substrate_dofs(rim=rim), options=opts, callback=callback)
