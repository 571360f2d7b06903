"""Scenes: TOML descriptions of crypt simulations and the tension patterns they prescribe.

See :mod:`cryptinfer.scene.config` (the file format, :func:`load_scene`) and
:mod:`cryptinfer.scene.profiles` (radial tension profiles, :func:`tension_pattern`,
:func:`neumann_margin`). The shipped default is ``cryptinfer/scenes/default.toml``.
"""
from .config import (DEFAULT_SCENE_PATH, PRESET_TOLERANCE_ERROR, PRESETS, EffectsConfig, OutputConfig, Scene, SceneError, SolverConfig,
                     SubstrateConfig, TensionConfig, TissueConfig, default_scene, load_scene, parse_scene,
                     scene_from_toml_string)
from .profiles import (MeasuredProfile, ParametricProfile, neumann_margin, read_profile_csv, scene_profile,
                       tension_pattern)

__all__ = ["DEFAULT_SCENE_PATH", "PRESET_TOLERANCE_ERROR", "PRESETS", "EffectsConfig", "OutputConfig", "Scene", "SceneError", "SolverConfig",
           "SubstrateConfig", "TensionConfig", "TissueConfig", "default_scene", "load_scene", "parse_scene",
           "scene_from_toml_string", "MeasuredProfile", "ParametricProfile", "neumann_margin", "read_profile_csv",
           "scene_profile", "tension_pattern"]
