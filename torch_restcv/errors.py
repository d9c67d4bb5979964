"""Exception classes of torch_restcv.

Every error raised for bad *input* (a scene file, a config, a texture) is one of these, and its
message names the file, the element or field, what was expected and what arrived, e.g.::

    scene.xml: <shape type="ply"> #3: filename 'meshes/a.ply' does not exist
"""

__all__ = ["SceneError", "ConfigError", "NumericalError"]


class SceneError(ValueError):
    """A scene description (file or dict) is malformed, incomplete or refers to missing data."""


class ConfigError(ValueError):
    """A render / batch / dataset configuration is invalid."""


class NumericalError(RuntimeError):
    """A guard caught a non-finite value while ``RenderConfig.debug_nonfinite`` is on.

    Raised on the *first* guard site that catches one; the message names the site (the key of
    ``frame.stats["nonfinite"]``) and the frame. Normal renders never raise it: the guard replaces
    the value and counts it (``torch_restcv.numerics``).
    """
