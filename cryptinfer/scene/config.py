"""Scene files: a TOML description of one crypt simulation, read into frozen dataclasses.

A scene declares the tissue, its tension pattern, the substrate, the optional effects, the
solver options and the outputs (docs/physics.md §4, §6). Every field has a default, so an
empty file is a valid scene (:func:`default_scene`); the shipped, fully commented default
is ``cryptinfer/scenes/default.toml`` (:data:`DEFAULT_SCENE_PATH`).

Units (docs/physics.md §1): lengths in micrometres (``*_um``), tensions in mN/m (= nN/um). The
tension pattern itself is dimensionless: tensions are in units of ``gamma_max`` and
positions/widths of the pattern in cell widths (``cell_width_um``); the runner multiplies
tensions by ``gamma_max_mN_per_m``.

Validation is strict: unknown sections and keys, wrong TOML types (a TOML integer is accepted
where a float is expected; a boolean is never accepted as a number and an integer never as a
boolean), out-of-range values and inconsistent combinations raise :class:`SceneError`, whose
message names the file, the ``[section] key`` and what was expected, e.g.
``scene.toml: [tissue] cell_width_um must be a number in [0.5, 100] um, got -2 (integer)``.

Example
-------
>>> from cryptinfer.scene import load_scene
>>> scene = load_scene("my_crypt.toml")            # doctest: +SKIP
>>> scene.tissue.rings, scene.tension.gamma_max_mN_per_m  # doctest: +SKIP
(6, 4.6)
"""
from __future__ import annotations

import math
import os
import tomllib
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Mapping

__all__ = [
    "SceneError", "Scene", "PRESETS", "PRESET_TOLERANCE_ERROR", "TissueConfig", "TensionConfig", "SubstrateConfig", "EffectsConfig",
    "SolverConfig", "OutputConfig", "CutConfig", "EnsembleConfig", "JITTERABLE", "load_scene", "parse_scene",
    "scene_from_toml_string", "default_scene", "DEFAULT_SCENE_PATH",
]

#: The shipped default scene (identical to :func:`default_scene`).
DEFAULT_SCENE_PATH = Path(__file__).resolve().parent.parent / "scenes" / "default.toml"


class SceneError(ValueError):
    """An invalid scene or tension-profile file; the message names file, key and expectation."""


# -- field specifications ----------------------------------------------------------------
# Each dataclass field carries metadata: kind (float | int | bool | choice | path),
# a predicate ``ok`` on the converted value and the human-readable ``expect`` text.

def _f(default, kind, expect, ok=None, choices=None, optional=False):
    return field(default=default, metadata=dict(kind=kind, expect=expect, ok=ok, choices=choices,
                                                optional=optional))


_pos = (lambda v: v > 0, "a positive number")
_nonneg = (lambda v: v >= 0, "a non-negative number")


def _between(lo, hi, open_lo=False, unit=""):
    """A rule for a number in ``[lo, hi]`` (``(lo, hi]`` with ``open_lo``): the bounds keep
    every value in the range the model and its float64 arithmetic handle (a cell of 1e-9 um, a
    tension of 1e300 mN/m would pass a sign check and fail deep inside the solve)."""
    u = f" {unit}" if unit else ""
    if open_lo:
        return (lambda v: lo < v <= hi, f"a number in ({lo:g}, {hi:g}]{u}")
    return (lambda v: lo <= v <= hi, f"a number in [{lo:g}, {hi:g}]{u}")


def _num(default, rule=_nonneg, optional=False):
    ok, expect = rule
    return _f(default, "float", expect, ok, optional=optional)


def _int(default, lo):
    return _f(default, "int", f"an integer >= {lo}", lambda v: v >= lo)


def _choice(default, choices):
    return _f(default, "choice", "one of " + ", ".join(repr(c) for c in choices), choices=tuple(choices))


_TENSION = _between(0.0, 100.0, unit="(gamma_max)")
_LENGTH = _between(0.0, 1e3, unit="(cell widths)")
_WIDTH = _between(0.05, 1e3, unit="(cell widths)")


@dataclass(frozen=True)
class TissueConfig:
    """``[tissue]``: the planar tessellation and the prismatic cells built on it.

    Attributes
    ----------
    tessellation : ``"hexagonal"`` (regular hexagons) or ``"voronoi"`` (jittered seeds).
    rings : int >= 1, rings of cells around the central cell (6 rings = 127 cells).
    cell_width_um : float in [0.5, 100], centre-to-centre distance of neighbouring cells (um); also the
        length unit of the tension pattern.
    cell_height_um : float in [0.5, 500], cell height (um); height / width in [0.1, 20].
    refinement : int >= 1, triangle segments per junction edge (``n`` of the mesh).
    voronoi_jitter : float in [0, 0.5), seed displacement in cell widths (voronoi only).
    seed : int >= 0, RNG seed of the voronoi jitter.
    """

    tessellation: str = _choice("hexagonal", ("hexagonal", "voronoi"))
    rings: int = _int(6, 1)
    cell_width_um: float = _num(6.0, _between(0.5, 100.0, unit="um"))
    cell_height_um: float = _num(18.0, _between(0.5, 500.0, unit="um"))
    refinement: int = _int(2, 1)
    voronoi_jitter: float = _f(0.15, "float", "a number in [0, 0.5)", lambda v: 0 <= v < 0.5)
    seed: int = _int(0, 0)


@dataclass(frozen=True)
class TensionConfig:
    """``[tension]``: the surface-tension pattern (docs/physics.md §6).

    Tensions are in units of ``gamma_max``; radii and widths in cell widths. The parametric
    profiles are Gaussian bumps over a baseline,

    ``apical(r) = apical_baseline + (apical_peak - apical_baseline) * exp(-(r - apical_peak_radius)**2 / (2 s_a**2))``

    with ``s_a = sqrt(apical_width**2 + broadening**2)`` (the widths are Gaussian standard
    deviations), the same for ``basal``; ``lateral`` is constant. So ``*_peak`` is the tension
    *at* the peak (1.0 = ``gamma_max``), and ``broadening`` widens the peaks in quadrature
    without changing their heights.

    Attributes
    ----------
    gamma_max_mN_per_m : float in (0, 1000], the tension scale gamma_max (mN/m = nN/um).
    source : ``"parametric"`` (the fields below) or ``"profile"`` (``profile_file``).
    profile_file : path or None; required iff ``source == "profile"``. A CSV read by
        :func:`cryptinfer.scene.profiles.read_profile_csv`; relative paths resolve against
        the scene file's directory (stored resolved, absolute).
    apical_baseline, apical_peak : float >= 0, apical tension far from / at the peak.
    apical_peak_radius : float >= 0, peak position (0 = crypt centre), cell widths.
    apical_width : float > 0, Gaussian SD of the apical peak, cell widths.
    basal_baseline, basal_peak, basal_peak_radius, basal_width : the same for the basal
        faces (the peak is the ring of the transit-amplifying zone).
    lateral : float >= 0, lateral tension per owner cell (also the lateral value of a
        measured profile without a lateral column). A lateral face shared by two cells
        carries ``2 * lateral``.
    broadening : float >= 0, extra Gaussian width added in quadrature to both peaks (cell
        widths); parametric profiles only.
    cell_noise_cv : float in [0, 1), per-cell multiplicative noise: every tension of cell
        ``c`` is scaled by ``max(0.05, 1 + cell_noise_cv * xi_c)``, ``xi_c`` standard normal
        from ``numpy.random.default_rng(cell_noise_seed)`` in cell order (0: off).
    cell_noise_seed : int >= 0, the seed of that noise.

    Notes
    -----
    Equilibrium needs the Neumann triangle inequality at every apical and basal junction,
    ``|gamma(c1) - gamma(c2)| <= lateral(c1) + lateral(c2)``; check a pattern with
    :func:`cryptinfer.scene.profiles.neumann_margin`. The defaults satisfy it on the default
    6-ring hexagonal patch with a margin of 0.063 gamma_max, and make the margin far from the
    crypt stress-free at the default cell size (:func:`cryptinfer.scene.profiles.margin_tension`).
    """

    gamma_max_mN_per_m: float = _num(4.6, _between(0.0, 1e3, open_lo=True, unit="mN/m"))
    source: str = _choice("parametric", ("parametric", "profile"))
    profile_file: str | None = _f(None, "path", "a file path (string)", optional=True)
    apical_baseline: float = _num(0.3, _TENSION)
    apical_peak: float = _num(1.0, _TENSION)
    apical_peak_radius: float = _num(0.0, _LENGTH)
    apical_width: float = _num(3.0, _WIDTH)
    basal_baseline: float = _num(0.3, _TENSION)
    basal_peak: float = _num(0.45, _TENSION)
    basal_peak_radius: float = _num(3.0, _LENGTH)
    basal_width: float = _num(1.5, _WIDTH)
    lateral: float = _num(0.1, _TENSION)
    broadening: float = _num(0.0, _LENGTH)
    cell_noise_cv: float = _f(0.0, "float", "a number in [0, 1)", lambda v: 0 <= v < 1)
    cell_noise_seed: int = _int(0, 0)


@dataclass(frozen=True)
class SubstrateConfig:
    """``[substrate]``: what the tissue sits on.

    ``kind = "rigid"`` (default) pins the basal nodes to ``z = 0`` (they slide in x, y) and
    fixes the outer lateral boundary; no substrate is meshed and the gel keys below are
    not used. ``kind = "neo-hookean"`` bonds the basal nodes to a compressible neo-Hookean
    gel block (docs/physics.md §5) meshed by extruding the basal triangulation downward.

    Attributes
    ----------
    rim : the patch's outer rim on the rigid substrate: ``"elastic"`` (default: the rim
        slides radially, its vertical edges upright, and is held by the surrounding tissue, an
        unbounded margin of the same tissue, through its tensions and shear modulus; the
        profile does not depend on the patch size; docs/physics.md §4), ``"rollers"`` (held
        in the plane, free to rise or sink), ``"clamped"`` (every rim node fixed),
        ``"sliding"`` (radially, with nothing holding it) or ``"free"``; see
        docs/robustness.md for what each does to the tractions. A gel run uses it for its
        rigid-substrate start; in the joint tissue-gel solve the rim keeps it where the gel
        has a margin (``margin_um > 0``; ``"rollers"`` and ``"free"`` are refused there) and
        is clamped where the gel ends under it.
    E_kPa : float > 0, the gel's Young's modulus (kPa); ``mu = E / (2 (1 + nu))``.
    nu : float in (-1, 0.5), Poisson's ratio.
    thickness_um : float > 0, gel thickness (um).
    layers : int >= 1, element layers through the thickness.
    grading : float >= 1, thickness ratio of consecutive layers (thin at the top).
    isotropic_top : bool, lower the grading where it would make the top layer thinner than the
        mean edge of the interface triangles, so that the top layer is that thick (uniform
        layers where even they are thinner; elements near the interface close to isotropic;
        default true; docs/usage.md).
    sides : ``"rollers"`` (horizontal displacement held, vertical free) or ``"fixed"``.
    margin_um : float >= 0, width (um) of gel beyond the patch's rim, a traction-free
        surface (docs/physics.md §5); 0 ends the gel block under the rim. With a margin the
        tissue's rim keeps ``rim`` in the joint solve (``"elastic"``, ``"sliding"`` or
        ``"clamped"``); without one it is clamped.
    volumetric : ``"nodal"`` (average nodal pressure, locking-free, default) or
        ``"element"`` (standard linear tetrahedra; lock as ``nu -> 0.5``).
    start : ``"rigid"`` (relax on the rigid substrate first, then on the gel) or ``"flat"``
        (start on the gel from the flat monolayer).
    """

    kind: str = _choice("rigid", ("rigid", "neo-hookean"))
    rim: str = _choice("elastic", ("clamped", "rollers", "elastic", "sliding", "free"))
    E_kPa: float = _num(1.0, _between(0.0, 1e6, open_lo=True, unit="kPa"))
    nu: float = _f(0.45, "float", "a number in (-1, 0.5)", lambda v: -1.0 < v < 0.5)
    thickness_um: float = _num(30.0, _between(0.5, 1e4, unit="um"))
    layers: int = _int(4, 1)
    grading: float = _f(1.5, "float", "a number in [1, 10]", lambda v: 1.0 <= v <= 10.0)
    isotropic_top: bool = _f(True, "bool", "a boolean (true or false)")
    sides: str = _choice("rollers", ("rollers", "fixed"))
    margin_um: float = _num(0.0, _between(0.0, 1e4, unit="um"))
    volumetric: str = _choice("nodal", ("nodal", "element"))
    start: str = _choice("rigid", ("rigid", "flat"))


@dataclass(frozen=True)
class EffectsConfig:
    """``[effects]``: optional energy terms.

    Attributes
    ----------
    line_tension : bool, add apical/basal junction line tension (off by default).
    line_tension_value : float >= 0, line tension in units of ``gamma_max * cell width``
        (nN when multiplied out).
    volume : ``"penalty"`` (``kappa/2 (V - V0)^2``) or ``"augmented"`` (augmented Lagrangian).
    kappa : float > 0, dimensionless volume stiffness; physical
        ``kappa_phys = kappa * gamma_max / cell_width**4`` (nN/um^5).
    """

    line_tension: bool = _f(False, "bool", "a boolean (true or false)")
    line_tension_value: float = _num(0.05, _between(0.0, 100.0))
    volume: str = _choice("penalty", ("penalty", "augmented"))
    kappa: float = _num(1e4, _between(0.0, 1e10, open_lo=True))


#: Solver presets (docs/accuracy.md): the settings each stands for. A preset fills every key
#: it names that the scene does not give; ``balanced`` is the default and equals the
#: dataclass defaults. ``solver.continuation`` is capped where the refinement is not divisible
#: by ``2**continuation`` and set to 0 with line tension.
PRESETS: dict[str, dict[str, Any]] = {
    "fast": {"tissue.refinement": 1, "solver.traction_tol_kPa": 1e-3, "solver.continuation": 0},
    "balanced": {"tissue.refinement": 2, "solver.traction_tol_kPa": 1e-4, "solver.continuation": 1},
    "accurate": {"tissue.refinement": 4, "solver.traction_tol_kPa": 1e-4, "solver.continuation": 2},
}

#: The largest change of the filtered normal traction, relative to its largest value, that
#: each preset's tolerance leaves against the same mesh solved 100x tighter
#: (docs/accuracy.md; tests/test_accuracy.py). Each preset's discretisation error, far larger
#: for ``fast`` and ``balanced``, is measured against the reference in the same page.
PRESET_TOLERANCE_ERROR = {"fast": 5e-3, "balanced": 1e-3, "accurate": 1e-3}


@dataclass(frozen=True)
class SolverConfig:
    """``[solver]``: relaxation options.

    Attributes
    ----------
    preset : ``"fast"``, ``"balanced"`` (default) or ``"accurate"``: the refinement,
        tolerances and continuation of :data:`PRESETS`, measured in docs/accuracy.md; keys
        the scene gives override the preset's.
    traction_tol_kPa : float > 0, the stopping tolerance on the residual traction (kPa): the
        largest residual force of ``W`` on a reduced coordinate per area it carries
        (:func:`~cryptinfer.solver.relax`), in the unit of the normal-traction output and the
        same at every refinement. From the preset unless given.
    gtol : float > 0 or omitted: the relative rule instead, ``||grad||_inf`` of the reduced
        coordinates relative to ``gamma_max * cell_width`` (a nodal force, which shrinks as
        the mesh is refined). Not with ``traction_tol_kPa``.
    xtol : float > 0, stopping tolerance on the outer-step displacement relative to the
        cell width (default 1e-4: 0.6 nm for 6 um cells; the residual traction is the
        criterion that decides, docs/accuracy.md).
    max_outer : int >= 1, maximum proximal (outer) steps.
    dtype : ``"float64"`` (default) or ``"float32"``.
    threads : int >= 1, torch intra-op threads (1 is usually fastest on 2-core machines); set
        by the command line and by each ensemble member's process, not by library calls
        (``simulate``, ``run_scene``), which leave torch's setting to their caller.
    continuation : int >= 0, coarse-to-fine levels: relax first at refinement
        ``n / 2**continuation`` (to ``max(traction_tol_kPa, 1e-4 gamma_max / cell_width)``,
        which is the fine tolerance for the default crypt), prolong exactly, and so on up to
        ``n`` (:func:`~cryptinfer.solver.relax_coarse_to_fine`). 0 = a direct relax.
        ``[tissue] refinement`` must be divisible by ``2**continuation``; not with line
        tension. From the preset unless given.
    precond : ``"auto"`` (default), ``"lu"`` or ``"amg"``: the Newton-CG preconditioner.
        ``"lu"``: sparse LU of the assembled element blocks; ``"amg"``: smoothed-aggregation
        multigrid for the gel's interior combined with the tissue's sparse LU
        (:mod:`cryptinfer.solver.amg`); ``"auto"``: ``"amg"`` on a gel, ``"lu"`` on the
        rigid substrate (docs/solver.md, measured in docs/benchmarks.md).
    """

    preset: str = _choice("balanced", tuple(PRESETS))
    traction_tol_kPa: float | None = _num(1e-4, _pos, optional=True)
    gtol: float | None = _num(None, _pos, optional=True)
    xtol: float = _num(1e-4, _pos)
    max_outer: int = _int(200, 1)
    dtype: str = _choice("float64", ("float64", "float32"))
    threads: int = _int(1, 1)
    continuation: int = _int(1, 0)
    precond: str = _choice("auto", ("auto", "lu", "amg"))


@dataclass(frozen=True)
class OutputConfig:
    """``[output]``: what is written.

    Attributes
    ----------
    vtu : bool, write viewer (``.vtu``) files.
    png : bool, write figures.
    traction_filter_width_um : float > 0, Gaussian filter width of the traction field (um);
        omitted = the cell width (resolved by :func:`parse_scene`, so a parsed scene always
        holds a number).
    profile_bins : int >= 2, radial bins of the azimuthally averaged profiles.
    sectors : int >= 2, angular sectors for the sector-wise profiles.
    """

    vtu: bool = _f(True, "bool", "a boolean (true or false)")
    png: bool = _f(True, "bool", "a boolean (true or false)")
    traction_filter_width_um: float | None = _num(None, _pos, optional=True)
    profile_bins: int = _int(20, 2)
    sectors: int = _int(6, 2)


@dataclass(frozen=True)
class CutConfig:
    """``[cut]``: a laser cut after the equilibrium (off unless the section is given;
    docs/physics.md §9, :mod:`cryptinfer.cuts`).

    Attributes
    ----------
    shape : ``"segment"`` or ``"disc"``.
    center_um : [x, y], the region's centre in the apical plane (um; the crypt axis is 0, 0).
    angle_deg : a segment's direction, degrees counter-clockwise from +x.
    length_um, width_um : a segment's length and width (um), > 0.
    radius_um : a disc's radius (um), > 0.
    faces : ``"apical"`` or ``"apical+lateral"`` (lateral faces to ``depth_um`` below the
        apical surface).
    residual : tension factor of the cut triangles, in (0, 1] (1e-3: nearly zero).
    viscosity : the recoil step's membrane modulus (units of gamma_max), > 0.
    relax : also relax to the new equilibrium after the cut (the opened cut): it converges or
        ends in a collapse report naming the cells (false: the first step only).
    """

    shape: str = _choice("segment", ("segment", "disc"))
    center_um: tuple = _f((0.0, 0.0), "pair", "a pair of numbers [x, y] (um)")
    angle_deg: float = _f(0.0, "float", "a number (degrees)", lambda v: True)
    length_um: float = _num(12.0, _pos)
    width_um: float = _num(1.5, _pos)
    radius_um: float = _num(3.0, _pos)
    faces: str = _choice("apical", ("apical", "apical+lateral"))
    depth_um: float = _num(0.0)
    residual: float = _f(1e-3, "float", "a number in (0, 1]", lambda v: 0 < v <= 1)
    viscosity: float = _num(20.0, _pos)
    relax: bool = _f(False, "bool", "a boolean (true or false)")


#: the ``[tension]`` fields an ensemble member may jitter
JITTERABLE = ("apical_baseline", "apical_peak", "apical_width", "basal_baseline", "basal_peak", "basal_peak_radius",
              "basal_width", "lateral")


@dataclass(frozen=True)
class EnsembleConfig:
    """``[ensemble]``: the perturbations of an ensemble's members (off unless the section is
    given; read by ``cryptinfer ensemble``, :mod:`cryptinfer.ensemble`; a single run ignores it).

    Attributes
    ----------
    n : int >= 1, members (per sweep value).
    seed : int >= 0, the root seed (``numpy.random.SeedSequence``).
    sd : table ``{field = SD}`` of jittered ``[tension]`` fields (:data:`JITTERABLE`), SDs
        >= 0 in the field's unit.
    cell_cv : float in [0, 1), per-cell multiplicative tension noise (``[tension]
        cell_noise_cv`` of each member, with its own seed).
    sweep_key : ``"section.key"`` of a scene value to sweep, or omitted.
    sweep_values : array of the swept values, numbers (required with ``sweep_key``; integers
        for an integer key such as ``tissue.rings``).
    """

    n: int = _int(8, 1)
    seed: int = _int(0, 0)
    sd: tuple = _f((), "table", "a table of [tension] fields and SDs, e.g. {basal_peak = 0.05}")
    cell_cv: float = _f(0.0, "float", "a number in [0, 1)", lambda v: 0 <= v < 1)
    sweep_key: str | None = _f(None, "string", "a scene key 'section.key' (a string)", optional=True)
    sweep_values: tuple = _f((), "numbers", "an array of numbers")


_SECTIONS: dict[str, type] = {
    "tissue": TissueConfig, "tension": TensionConfig, "substrate": SubstrateConfig,
    "effects": EffectsConfig, "solver": SolverConfig, "output": OutputConfig, "cut": CutConfig,
    "ensemble": EnsembleConfig,
}
_OPTIONAL_SECTIONS = ("cut", "ensemble")   # off unless given


@dataclass(frozen=True)
class Scene:
    """A fully resolved scene (all sections, every field set).

    ``source`` (the file it came from, or ``"<string>"``/``"<default>"``) and ``explicit``
    (the keys the source gave) are informative only: not compared by ``==`` and not part
    of :meth:`to_dict`.
    """

    tissue: TissueConfig = field(default_factory=TissueConfig)
    tension: TensionConfig = field(default_factory=TensionConfig)
    substrate: SubstrateConfig = field(default_factory=SubstrateConfig)
    effects: EffectsConfig = field(default_factory=EffectsConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    cut: CutConfig | None = None
    ensemble: EnsembleConfig | None = None
    source: str = field(default="<default>", compare=False)
    #: the ``"section.key"`` names the source gave (the rest are defaults or the preset's)
    explicit: frozenset = field(default=frozenset(), compare=False, repr=False)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Nested ``{section: {key: value}}``, JSON-serialisable (paths as strings).

        ``parse_scene(scene.to_dict()) == scene``.
        """
        d = {name: asdict(getattr(self, name)) for name in _SECTIONS if getattr(self, name) is not None}
        if "cut" in d:
            d["cut"]["center_um"] = list(d["cut"]["center_um"])
        if "ensemble" in d:
            d["ensemble"]["sd"] = dict(d["ensemble"]["sd"])
            d["ensemble"]["sweep_values"] = list(d["ensemble"]["sweep_values"])
            if d["ensemble"]["sweep_key"] is None:
                del d["ensemble"]["sweep_key"]
        return d

    def without_ensemble(self) -> "Scene":
        """This scene without its ``[ensemble]`` section (what each member runs)."""
        return replace(self, ensemble=None)

    def updated(self, overrides: Mapping[str, Any]) -> "Scene":
        """A validated copy with ``{"section.key": value}`` overrides (e.g. for ensembles).

        Overriding ``solver.preset`` re-resolves the keys the preset governs, except those the
        scene gave explicitly (:attr:`explicit`: a scene parsed from a written-out record,
        ``to_dict()`` or an archive's ``/config``, gave every key) or the overrides give; overriding ``solver.gtol``
        (the relative rule) switches ``traction_tol_kPa`` off and the other way round.
        Raises :class:`SceneError` like :func:`parse_scene` for invalid keys or values.
        """
        d = self.to_dict()
        # the two stopping rules exclude each other: overriding one switches the other off
        for key, other in (("solver.gtol", "traction_tol_kPa"), ("solver.traction_tol_kPa", "gtol")):
            if overrides.get(key) is not None and f"solver.{other}" not in overrides:
                d["solver"][other] = None
        if "solver.continuation" not in self.explicit and "solver.continuation" not in overrides:
            d["solver"].pop("continuation", None)   # the preset's, re-capped to the (new) refinement
        if "solver.preset" in overrides:
            for dotted in PRESETS[self.solver.preset]:
                sec, _, key = dotted.partition(".")
                if dotted not in self.explicit and dotted not in overrides:
                    d[sec].pop(key, None)
        for dotted, value in overrides.items():
            sec, _, key = str(dotted).partition(".")
            if sec in _OPTIONAL_SECTIONS and sec not in d and key:
                d[sec] = {}   # an override turns an optional section on
            if sec not in d or not key:
                raise SceneError(f"{self.source}: override {dotted!r} must be 'section.key' with section one of "
                                 + ", ".join(_SECTIONS))
            d[sec][key] = value
        # traction filter width was resolved from the cell width: re-resolve if that changes
        if "tissue.cell_width_um" in overrides and "output.traction_filter_width_um" not in overrides \
                and self.output.traction_filter_width_um == self.tissue.cell_width_um:
            d["output"]["traction_filter_width_um"] = None
        new = parse_scene(d, source=self.source)
        return replace(new, explicit=self.explicit | frozenset(str(k) for k in overrides))


# -- parsing -----------------------------------------------------------------------------

def _toml_type(v: Any) -> str:
    if isinstance(v, bool):
        return "boolean"
    if isinstance(v, int):
        return "integer"
    if isinstance(v, float):
        return "float"
    if isinstance(v, str):
        return "string"
    if isinstance(v, Mapping):
        return "table"
    if isinstance(v, (list, tuple)):
        return "array"
    return type(v).__name__


def _convert(src: str, section: str, f, v: Any) -> Any:
    m = f.metadata
    kind, expect = m["kind"], m["expect"]

    def bad(extra=""):
        return SceneError(f"{src}: [{section}] {f.name} must be {expect}, got {v!r} ({_toml_type(v)}){extra}")

    if v is None:
        if m["optional"]:
            return None
        raise bad()
    if kind == "float":
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise bad()
        x = float(v)
        if not math.isfinite(x) or not m["ok"](x):
            raise bad()
        return x
    if kind == "int":
        if isinstance(v, bool) or not isinstance(v, int) or not m["ok"](v):
            raise bad()
        return int(v)
    if kind == "bool":
        if not isinstance(v, bool):
            raise bad()
        return v
    if kind == "choice":
        if not isinstance(v, str):
            raise bad()
        if v not in m["choices"]:
            raise bad()
        return v
    if kind == "pair":
        if not isinstance(v, (list, tuple)) or len(v) != 2 or any(isinstance(u, bool) or not isinstance(u, (int, float))
                                                              or not math.isfinite(float(u)) for u in v):
            raise bad()
        return (float(v[0]), float(v[1]))
    if kind == "path":
        if not isinstance(v, (str, os.PathLike)) or str(v) == "":
            raise bad()
        return os.fspath(v)
    if kind == "string":
        if not isinstance(v, str) or not v:
            raise bad()
        return v
    if kind == "numbers":
        if not isinstance(v, (list, tuple)) or any(isinstance(u, bool) or not isinstance(u, (int, float))
                                                   or not math.isfinite(float(u)) for u in v):
            raise bad()
        return tuple(u if isinstance(u, int) else float(u) for u in v)   # integers stay integers (rings)
    if kind == "table":
        if not isinstance(v, Mapping):
            raise bad()
        out = []
        for k, u in v.items():
            if k not in JITTERABLE:
                raise SceneError(f"{src}: [{section}] {f.name}: cannot jitter {k!r}; jitterable [tension] fields: "
                                 + ", ".join(JITTERABLE))
            if isinstance(u, bool) or not isinstance(u, (int, float)) or not math.isfinite(float(u)) or u < 0:
                raise SceneError(f"{src}: [{section}] {f.name}: the SD of {k} must be a number >= 0, got {u!r}")
            out.append((str(k), float(u)))
        return tuple(sorted(out))
    raise AssertionError(kind)  # pragma: no cover


def parse_scene(data: Mapping[str, Any], source: str = "<string>", base_dir: str | os.PathLike | None = None) -> Scene:
    """Validate a scene mapping (as read from TOML) into a :class:`Scene`.

    Parameters
    ----------
    data : ``{section: {key: value}}``; missing sections and keys take their defaults.
    source : name used in error messages and stored as ``Scene.source`` (a file path, or
        ``"<string>"``).
    base_dir : directory against which a relative ``[tension] profile_file`` resolves;
        default: the directory of ``source`` when it names a file, else the current
        working directory.

    Returns
    -------
    Scene, with ``profile_file`` absolute and ``traction_filter_width_um`` resolved.

    Raises
    ------
    SceneError
        Unknown section/key, wrong type, out-of-range value, ``profile_file`` missing with
        ``source = "profile"`` (or given without it) or not an existing file.
    """
    src = str(source)
    if not isinstance(data, Mapping):
        raise SceneError(f"{src}: a scene must be a table of sections, got {_toml_type(data)}")
    unknown = [k for k in data if k not in _SECTIONS]
    if unknown:
        k = unknown[0]
        what = f"section [{k}]" if isinstance(data[k], Mapping) else f"top-level key {k!r}"
        raise SceneError(f"{src}: unknown {what}; expected sections: " + ", ".join(f"[{s}]" for s in _SECTIONS))
    parts = {}
    for name, cls in _SECTIONS.items():
        if name in _OPTIONAL_SECTIONS and name not in data:
            parts[name] = None
            continue
        sec = data.get(name, {})
        if not isinstance(sec, Mapping):
            raise SceneError(f"{src}: {name} must be a table [{name}], got {sec!r} ({_toml_type(sec)})")
        flds = {f.name: f for f in fields(cls)}
        for k in sec:
            if k not in flds:
                raise SceneError(f"{src}: [{name}] unknown key {k!r}; expected one of: " + ", ".join(flds))
        kw = {k: _convert(src, name, flds[k], v) for k, v in sec.items()}
        parts[name] = kw
    # cross-field rules
    ten = parts["tension"]
    src_kind = ten.get("source", "parametric")
    pf = ten.get("profile_file")
    if src_kind == "profile" and pf is None:
        raise SceneError(f"{src}: [tension] profile_file is required when source = 'profile'")
    if src_kind != "profile" and pf is not None:
        raise SceneError(f"{src}: [tension] profile_file is given but source = {src_kind!r}; "
                         f"set source = 'profile' or remove profile_file")
    if pf is not None:
        p = Path(pf).expanduser()
        if not p.is_absolute():
            if base_dir is None:
                base_dir = Path(src).parent if not src.startswith("<") else Path.cwd()
            p = Path(base_dir) / p
        p = p.resolve()
        if not p.is_file():
            raise SceneError(f"{src}: [tension] profile_file {pf!r} does not exist (resolved to {str(p)!r})")
        ten["profile_file"] = str(p)
    explicit = frozenset(f"{name}.{k}" for name, kw in parts.items() if kw is not None for k in kw)
    _apply_preset(src, parts)
    tissue = TissueConfig(**parts["tissue"])
    aspect = tissue.cell_height_um / tissue.cell_width_um
    if not 0.1 <= aspect <= 20.0:
        raise SceneError(f"{src}: [tissue] cell_height_um / cell_width_um = {tissue.cell_height_um:g} / "
                         f"{tissue.cell_width_um:g} = {aspect:.3g} is outside [0.1, 20]: cells that flat or that "
                         f"tall degenerate the prism mesh")
    levels = parts["solver"].get("continuation", 0)
    if levels and tissue.refinement % 2**levels:
        raise SceneError(f"{src}: [solver] continuation = {levels} needs [tissue] refinement divisible by "
                         f"2**{levels} = {2**levels}, got refinement = {tissue.refinement}")
    if levels and parts["effects"].get("line_tension", False):
        raise SceneError(f"{src}: [solver] continuation = {levels} cannot carry [effects] line_tension across "
                         f"refinements; set continuation = 0 or line_tension = false")
    sub = SubstrateConfig(**parts["substrate"])
    if sub.kind == "neo-hookean" and sub.margin_um > 0 and sub.rim not in ("elastic", "sliding", "clamped"):
        raise SceneError(f"{src}: [substrate] rim = {sub.rim!r} with a gel margin (margin_um = {sub.margin_um:g}): on a "
                         f"gel the rim is 'elastic', 'sliding' or 'clamped' (its basal nodes are the gel's surface nodes)")
    ens = parts["ensemble"]
    if ens is not None:
        key, vals = ens.get("sweep_key"), ens.get("sweep_values", ())
        if (key is None) != (not vals):
            raise SceneError(f"{src}: [ensemble] sweep_key and sweep_values go together (a key and at least one value)")
        if key is not None:
            sec, _, k = key.partition(".")
            if sec not in _SECTIONS or sec in _OPTIONAL_SECTIONS or k not in {f.name for f in fields(_SECTIONS[sec])}:
                raise SceneError(f"{src}: [ensemble] sweep_key {key!r} is not a scene key 'section.key' (sections: "
                                 + ", ".join(s for s in _SECTIONS if s not in _OPTIONAL_SECTIONS) + ")")
    out = parts["output"]
    if out.get("traction_filter_width_um") is None:
        out["traction_filter_width_um"] = tissue.cell_width_um
    return Scene(tissue=tissue, tension=TensionConfig(**ten), substrate=sub,
                 effects=EffectsConfig(**parts["effects"]), solver=SolverConfig(**parts["solver"]),
                 output=OutputConfig(**out), cut=None if parts["cut"] is None else CutConfig(**parts["cut"]),
                 ensemble=None if ens is None else EnsembleConfig(**ens), source=src, explicit=explicit)


def _apply_preset(src: str, parts: dict) -> None:
    """Fill the keys of ``[solver] preset`` (:data:`PRESETS`) that ``parts`` does not give,
    in place; ``gtol`` (the relative rule) and ``traction_tol_kPa`` exclude each other."""
    sol = parts["solver"]
    if sol.get("gtol") is not None and sol.get("traction_tol_kPa") is not None:
        raise SceneError(f"{src}: [solver] gtol (the relative rule) and traction_tol_kPa (the traction rule) "
                         f"exclude each other; give one")
    if sol.get("traction_tol_kPa", 0) is None:
        del sol["traction_tol_kPa"]    # an explicit None (a written-out scene with gtol): the rule decides below
    given_levels = "continuation" in sol
    for dotted, value in PRESETS[sol.get("preset", "balanced")].items():
        sec, _, key = dotted.partition(".")
        parts[sec].setdefault(key, value)
    if sol.get("gtol") is not None:
        sol["traction_tol_kPa"] = None
    if not given_levels:
        n, levels = parts["tissue"]["refinement"], sol["continuation"]
        while levels and n % 2**levels:
            levels -= 1
        sol["continuation"] = 0 if parts["effects"].get("line_tension", False) else levels


def scene_from_toml_string(text: str, source: str = "<string>", base_dir: str | os.PathLike | None = None) -> Scene:
    """Parse TOML text into a :class:`Scene` (see :func:`parse_scene`); syntax errors raise SceneError."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SceneError(f"{source}: invalid TOML: {e}") from e
    return parse_scene(data, source=source, base_dir=base_dir)


def load_scene(path: str | os.PathLike) -> Scene:
    """Read a scene TOML file (relative ``profile_file`` resolves against its directory).

    Raises
    ------
    SceneError
        The file cannot be read, is not valid TOML, or is not a valid scene.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise SceneError(f"{p}: cannot read scene file: {e}") from e
    return scene_from_toml_string(text, source=str(p), base_dir=p.resolve().parent)


def default_scene() -> Scene:
    """The built-in default scene (the same as an empty TOML file and as ``default.toml``)."""
    return parse_scene({}, source="<default>")

