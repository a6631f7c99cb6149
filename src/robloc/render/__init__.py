"""Rendering with MuJoCo: the scene built from a robot and a camera, and colour, mask and depth per frame."""

from robloc.render.renderer import Renderer, RenderResult
from robloc.render.scene import Light, SceneConfig

__all__ = ["Light", "RenderResult", "Renderer", "SceneConfig"]
