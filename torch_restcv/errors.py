"""Exception classes of torch_restcv.

Every error raised for bad *input* (a scene file, a config, a texture) is one of these, and its
message names the file, the element or field, what was expected and what arrived, e.g.::

    scene.xml: <shape type="ply"> #3: filename 'meshes/a.ply' does not exist
"""

__all__ = ["SceneError", "ConfigError"]


class SceneError(ValueError):
    """A scene description (file or dict) is malformed, incomplete or refers to missing data."""


class ConfigError(ValueError):
    """A render / batch / dataset configuration is invalid."""
