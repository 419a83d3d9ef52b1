"""Procedural static scenes rendered by analytic ray casting, with exact ground truth."""

from controlbench.scenes.library import SCENE_KINDS, Scene, build_scene
from controlbench.scenes.paths import PATH_FAMILIES, SPEEDS, PathSpec, camera_path
from controlbench.scenes.render import RenderSpec, render_clip

__all__ = [
    "SCENE_KINDS",
    "PATH_FAMILIES",
    "SPEEDS",
    "Scene",
    "PathSpec",
    "RenderSpec",
    "build_scene",
    "camera_path",
    "render_clip",
]
