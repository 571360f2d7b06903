"""Options shared by the commands that relax a scene (``run``, ``cut``, ``ensemble``, ``fit``):
``--preset`` and ``--threads``, and how they reach the scene and torch."""
from __future__ import annotations

import torch

from .scene.config import PRESETS

__all__ = ["add_preset_option", "apply_cli_overrides"]


def apply_cli_overrides(scene, args):
    """``scene`` with the command line's ``--threads`` and ``--preset`` (when given), and
    torch's intra-op thread count set to its ``[solver] threads``: the commands set it here,
    the library never does (an ensemble's workers set their own)."""
    o = {}
    if getattr(args, "threads_given", False):
        o["solver.threads"] = args.threads
    if getattr(args, "preset", None) is not None:
        o["solver.preset"] = args.preset
    scene = scene.updated(o) if o else scene
    torch.set_num_threads(scene.solver.threads)
    return scene


def add_preset_option(p) -> None:
    """``--preset`` of the commands that relax a scene."""
    p.add_argument("--preset", choices=sorted(PRESETS), default=None,
                   help="solver preset (refinement, tolerances, continuation; docs/accuracy.md); keys the scene "
                        "gives override it (default: the scene's [solver] preset, else balanced)")
