"""The exception raised by :mod:`torch_restcv.io`."""

__all__ = ["ImageIOError"]


class ImageIOError(ValueError):
    """An image file could not be read or written, or an image argument is malformed.

    The message names the path (where there is one), what was expected and what arrived, e.g.::

        out/frame.exr: cannot read EXR: Unable to open 'out/frame.exr' for read
    """
