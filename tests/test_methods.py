"""The method table (torch_restcv.methods): the one place that says what each method is, and what reads it.

A method is its integrator module plus one row: the row's module must register exactly the row's name,
the config's choices, the scene-feature pipeline's method sets, the bench and the dataset writer must
all come from the table, the Renderer must ask the integrator (not its class) for its reuse parts, and
the table itself must import without torch (so that config validation and ``--help`` stay cheap).
"""
import importlib
import subprocess
import sys

import pytest

import torch_restcv as trc
from torch_restcv.methods import (METHOD_TABLE, METHODS, direct_reuse_methods, method_info, path_reuse_methods,
                                  temporal_methods)


def test_every_row_registers_its_integrator():
    from torch_restcv.integrators.base import INTEGRATORS

    for m in METHOD_TABLE:
        importlib.import_module(m.module)
        assert m.name in INTEGRATORS, m
        assert INTEGRATORS[m.name].__module__ == m.module, (m.name, INTEGRATORS[m.name].__module__)
    assert set(INTEGRATORS) == set(METHODS)
    assert METHODS == trc.METHODS and len(set(METHODS)) == len(METHODS)
    with pytest.raises(KeyError, match="known"):
        method_info("nope")


def test_config_and_pipeline_read_the_table():
    from torch_restcv.bench.config import TEMPORAL_METHODS
    from torch_restcv.dataset import TEMPORAL_FREE_METHODS
    from torch_restcv.render import IMPLEMENTED_METHODS
    from torch_restcv.scene import features

    for name in METHODS:
        assert trc.RenderConfig(method=name).method == name
        info = method_info(name)
        if info.settings is not None:       # the settings block the row names exists
            assert hasattr(trc.RenderConfig(), info.settings), info
    with pytest.raises(trc.ConfigError):
        trc.RenderConfig(method="nope")
    assert features._TEMPORAL_METHODS == temporal_methods() == set(TEMPORAL_METHODS)
    assert features._PT_REUSE_METHODS == path_reuse_methods()
    assert set(TEMPORAL_FREE_METHODS) == set(METHODS) - temporal_methods() == {"pt"}
    assert direct_reuse_methods() == {"restir_di", "restcv_di"}
    assert IMPLEMENTED_METHODS == METHODS
    from torch_restcv.cv import CVMode

    for name in path_reuse_methods():      # a path method's name is its CV mode's value
        assert CVMode(name).value == name


def test_renderer_asks_the_integrator_for_its_reuse_parts():
    scene = trc.scenes.cornell_box(width=8, height=8)
    for name in METHODS:
        r = trc.Renderer(scene, trc.RenderConfig(method=name, max_depth=3, aovs=[]))
        r.render_frame()
        info = method_info(name)
        assert (r._pt is not None) == (info.reuses == "paths"), name
        assert (r._pt_state is not None) == (info.reuses == "paths"), name
        if info.reuses == "direct":
            assert r._di is r.integrator and r._di_state is r.state
        if info.reuses == "none":
            assert r._di is None and r._di_state is None


def test_the_table_imports_without_torch():
    code = "import sys; import torch_restcv.methods as m; print(len(m.METHODS)); assert 'torch' not in sys.modules"
    # the package __init__ is lazy; importing the submodule must not pull torch in
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert int(out.stdout) == len(METHOD_TABLE)
