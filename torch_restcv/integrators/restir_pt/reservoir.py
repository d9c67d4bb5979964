"""The ReSTIR PT reservoir lives in :mod:`torch_restcv.reservoir` (one home for reservoirs and RIS).

These names are kept for the candidate generator (``candidates.py``) and older imports:
``p_hat`` is :func:`~torch_restcv.reservoir.path_target`, ``resample`` is
:func:`~torch_restcv.reservoir.resample_paths`.
"""
from ...reservoir import PATH_STORED_FIELDS as STORED_FIELDS
from ...reservoir import PathReservoir, path_target as p_hat, resample_paths as resample

__all__ = ["PathReservoir", "p_hat", "resample", "STORED_FIELDS"]
