"""Scenes: the flat-tensor :class:`Scene`, its :class:`Camera`, loaders and the built-in Cornell box.

    from torch_restcv.scene import load_scene, cornell_box
    scene = load_scene("scene.xml", resx=64, resy=64)   # Mitsuba 3 XML, YAML, mesh files or dicts
    box = cornell_box("glossy")
"""
from .builtin import CORNELL_VARIANTS, cornell_box, cornell_box_dict
from .loader import load_scene
from .scene import Camera, Scene
from .features import SceneFeatures

__all__ = ["load_scene", "Scene", "Camera", "SceneFeatures", "cornell_box", "cornell_box_dict", "CORNELL_VARIANTS"]
