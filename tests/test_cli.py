import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from torch_restcv.cli import main
from torch_restcv.errors import ConfigError
from torch_restcv.jobs import apply_overrides, load_job

REPO = Path(__file__).resolve().parents[1]


def _job(tmp_path, **over):
    data = {"scene": "builtin:cornell_box", "render": {"method": "pt", "width": 16, "height": 12, "spp": 2, "max_depth": 3},
            "output": {"dir": str(tmp_path / "out")}}
    data.update(over)
    p = tmp_path / "job.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


def test_render_writes_exr_png_and_config(tmp_path):
    from torch_restcv.io import read_exr

    assert main(["render", str(_job(tmp_path)), "--set", "render.spp=3", "-q"]) == 0
    out = tmp_path / "out"
    exr = out / "cornell_box_pt_0000.exr"
    assert exr.exists() and (out / "cornell_box_pt_0000.png").exists()
    layers = read_exr(exr)
    assert layers["color"].shape == (12, 16, 3) and layers["depth"].shape == (12, 16, 1)
    assert np.isfinite(layers["color"]).all() and layers["color"].mean() > 0
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    assert cfg["render"]["spp"] == 3 and "git" in cfg["_run"]
    assert not list(out.glob("*.tmp*")), "temporary files left behind"


def test_reference_command(tmp_path):
    assert main(["reference", str(_job(tmp_path)), "--spp", "8", "-q"]) == 0
    assert (tmp_path / "out" / "cornell_box_reference_8spp.exr").exists()


def test_info_prints_features(capsys):
    from torch_restcv.scene import cornell_box_dict  # noqa: F401  (the info command takes files)

    from torch_restcv.testing.checkout import shared_scene

    scene = shared_scene("cornell-box/scene.xml")
    assert main(["info", str(scene)]) == 0
    out = capsys.readouterr().out
    assert '"triangles"' in out and '"emissive_triangles": 2' in out


def test_info_on_the_repository_scene(capsys):
    """The README's `info` example runs on a scene the clone has (configs/scenes/glossy_room.xml); it
    loads in Mitsuba (which merges the meshes that share a BSDF, so only the emitters are counted), and
    every method renders it finite."""
    import torch

    import torch_restcv as trc

    path = REPO / "configs" / "scenes" / "glossy_room.xml"
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert '"emissive_triangles": 2' in out and '"roughconductor"' in out
    mi = pytest.importorskip("mitsuba")
    mi.set_variant("scalar_rgb")
    ms = mi.load_file(str(path))
    scene = trc.load_scene(path, resx=16, resy=12)
    assert len(scene.shape_names) == 9 and len(ms.emitters()) == 2
    for method in ("pt", "restir_di", "restir_pt", "restcv"):
        r = trc.Renderer(scene, trc.RenderConfig(method=method, max_depth=4, aovs=[]))
        for _ in range(2):
            f = r.render_frame()
        assert bool(torch.isfinite(f.color).all()) and float(f.color.mean()) > 0.01, method


@pytest.mark.parametrize("override,field", [("render.spp=-1", "render.spp"), ("render.method=nope", "render.method"),
                                            ("render.bogus=1", "render.bogus"), ("frames=0", "frames")])
def test_bad_config_names_field(tmp_path, capsys, override, field):
    assert main(["render", str(_job(tmp_path)), "--set", override, "-q"]) == 2
    err = capsys.readouterr().err
    assert "job.yaml" in err and field in err
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").glob("*.exr"))


def test_missing_config_and_scene(tmp_path, capsys):
    assert main(["render", str(tmp_path / "nope.yaml")]) == 2
    assert "nope.yaml" in capsys.readouterr().err
    assert main(["render", str(_job(tmp_path, scene="missing/scene.xml")), "-q"]) == 2
    assert "scene.xml" in capsys.readouterr().err


def test_overrides_parse_yaml_values():
    d = apply_overrides({"render": {"spp": 1}}, ["render.spp=4", "render.jitter=true", "output.dir=x/y"])
    assert d == {"render": {"spp": 4, "jitter": True}, "output": {"dir": "x/y"}}
    with pytest.raises(ConfigError):
        apply_overrides({}, ["novalue"])


def test_shipped_configs_validate():
    for p in sorted((REPO / "configs").glob("*.yaml")):
        load_job(p)


def test_module_entry_point_help():
    r = subprocess.run([sys.executable, "-m", "torch_restcv", "--help"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "render" in r.stdout and "reference" in r.stdout


@pytest.mark.parametrize("spp", ["0", "-5"])
def test_reference_rejects_non_positive_spp(tmp_path, capsys, spp):
    """0 used to fall back to the job's 4096 spp and -5 rendered 1 spp with exit status 0."""
    assert main(["reference", str(_job(tmp_path)), "--spp", spp, "-q"]) == 2
    err = capsys.readouterr().err
    assert "--spp" in err and spp in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("kw", [{"spp": 0}, {"spp": -3}, {"spp": 2.5}, {"spp": 8, "passes": 0}, {"spp": 8, "batch_spp": -1}])
def test_render_reference_rejects_bad_counts(kw):
    import torch_restcv as trc

    scene = trc.scenes.cornell_box(width=4, height=4)
    with pytest.raises(ConfigError, match=next(k for k, v in kw.items() if not (isinstance(v, int) and v > 0))):
        trc.render_reference(scene, trc.RenderConfig(max_depth=2), **kw)


def test_reference_progress_on_stderr_by_default(tmp_path, capsys):
    assert main(["reference", str(_job(tmp_path)), "--spp", "4"]) == 0
    cap = capsys.readouterr()
    assert "reference" in cap.err and "pass" in cap.err        # the tqdm bar (stderr), with its unit
    assert "4 spp" in cap.out                                   # the summary line (stdout)
    assert main(["reference", str(_job(tmp_path)), "--spp", "4", "--no-progress"]) == 0
    cap = capsys.readouterr()
    assert "pass" not in cap.err and "4 spp" in cap.out


def test_help_and_config_errors_do_not_import_torch(tmp_path):
    """`--help` and invalid job, dataset and bench files answer without importing torch (6-22 s on a loaded machine)."""
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"scene": "builtin:cornell_box", "render": {"device": "cpu", "spp": 4, "widht": 64}}))
    bad_dataset = tmp_path / "bad_dataset.yaml"
    bad_dataset.write_text(yaml.safe_dump({"scenes": ["builtin:cornell_box"], "render": {"device": "cpu", "width": 8},
                                           "methods": ["pt", "restir_pt"], "camera": {"mode": "scene", "framez": 2}}))
    bad_variant = tmp_path / "bad_variant.yaml"
    bad_variant.write_text(yaml.safe_dump({"scenes": ["builtin:cornell_box:shiny"], "camera": {"mode": "scene"}}))
    bad_bench = tmp_path / "bad_bench.yaml"
    bad_bench.write_text(yaml.safe_dump({"entries": [{"scene": "builtin:cornell_box", "render": {"device": "cpu"},
                                                      "methods": [{"method": "pt", "spp": [1, 2]}, {"method": "restir_pt"}]}]}))
    code = f"""
import sys
from torch_restcv.cli import main
for argv in (["--help"], ["render", "--help"], ["reference", "--help"], ["dataset", "--help"], ["bench", "--help"]):
    try:
        main(argv)
    except SystemExit as e:
        assert e.code == 0, (argv, e.code)
assert main(["render", {str(bad)!r}]) == 2
assert main(["reference", {str(bad)!r}, "--spp", "0"]) == 2
assert main(["reference", {str(bad)!r}]) == 2
assert main(["dataset", {str(bad_dataset)!r}]) == 2                                   # unknown key in the file
assert main(["dataset", {str(bad_dataset)!r}, "--set", "camera.framez=1", "--set", "camera.frames=0"]) == 2
assert main(["bench", {str(bad_bench)!r}, "--set", "entries.0.methods.1.render.widht=8"]) == 2   # a bad --set
assert main(["bench", {str(bad_bench)!r}, "--quick", "--set", "entries.0.resolution=-3"]) == 2
assert main(["dataset", {str(bad_variant)!r}]) == 2
assert main(["bench", {str(bad_bench)!r}, "--set", "entries.0.scene=builtin:cornell_box:shiny"]) == 2
import torch_restcv as trc
trc.ConfigError, trc.SceneError, trc.__version__
trc.bench.load_bench_config, trc.dataset_config.DatasetConfig
loaded = sorted(m for m in sys.modules if m == "torch" or m.startswith("torch."))
assert not loaded, loaded
print("OK")
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=tmp_path,
                       env={**os.environ, "PYTHONPATH": str(REPO)})
    assert r.returncode == 0 and r.stdout.strip().endswith("OK"), r.stdout + r.stderr
    assert "render.widht" in r.stderr and "bad.yaml" in r.stderr
    # Each error names the file and the field.
    assert "bad_dataset.yaml: camera.framez" in r.stderr
    assert "bad_dataset.yaml: camera.frames" in r.stderr
    assert "bad_bench.yaml: entries.0.methods.1.render.widht" in r.stderr
    assert "bad_bench.yaml: entries.0.resolution" in r.stderr
    assert "bad_variant.yaml: scenes[0]: unknown built-in 'builtin:cornell_box:shiny'" in r.stderr
    assert "bad_bench.yaml: entries.0.scene: unknown built-in scene 'builtin:cornell_box:shiny'" in r.stderr


def test_dataset_and_bench_valid_files_reach_the_renderer(tmp_path, monkeypatch):
    """The CLI validates first and then runs the renderer's entry point on the validated config."""
    import torch_restcv.bench.run as bench_run
    import torch_restcv.dataset as dataset
    from torch_restcv.dataset_config import DatasetConfig

    seen = {}

    def fake_run_dataset(cfg, **kw):
        seen["dataset"] = (cfg, kw)
        return {"missing": 0}

    monkeypatch.setattr(dataset, "run_dataset", fake_run_dataset)
    ds = tmp_path / "ds.yaml"
    ds.write_text(yaml.safe_dump({"scenes": ["builtin:cornell_box"], "render": {"device": "cpu"}, "camera": {"mode": "scene"}}))
    assert main(["dataset", str(ds), "--set", "camera.frames=3", "-q"]) == 0
    cfg, kw = seen["dataset"]
    assert isinstance(cfg, DatasetConfig) and cfg.camera.frames == 3 and kw["progress"] is False

    def fake_run_bench(config, **kw):
        seen["bench"] = (config, kw)
        raise ConfigError("stop here")

    monkeypatch.setattr(bench_run, "run_bench", fake_run_bench)
    bb = tmp_path / "bb.yaml"
    bb.write_text(yaml.safe_dump({"entries": [{"scene": "builtin:cornell_box", "methods": [{"method": "pt"}]}]}))
    assert main(["bench", str(bb), "--quick", "--set", "defaults.frames=2", "--no-mitsuba", "-q"]) == 2
    config, kw = seen["bench"]
    assert config == str(bb) and kw["quick"] is True and kw["overrides"] == ["defaults.frames=2"] and kw["mitsuba"] is False


def test_lazy_package_names_resolve():
    import torch_restcv as trc

    for name in trc.__all__:
        assert getattr(trc, name) is not None, name
    assert trc.scenes.cornell_box is trc.scene.cornell_box
    assert trc.load_scene is trc.scenes.load_scene and callable(trc.diff.trace_paths)
    with pytest.raises(AttributeError):
        trc.no_such_name


def test_cli_warnings_are_one_line_naming_the_file(tmp_path, capsys):
    """A scene warning on the command line is one ``warning: FILE: ...`` line (no source-line echo)."""
    import warnings

    obj = tmp_path / "degenerate.obj"
    obj.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 2 2 2\nf 1 2 3\nf 4 4 4\n")
    before = warnings.showwarning
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        assert main(["info", str(obj)]) == 0
    err = capsys.readouterr().err.splitlines()
    lines = [ln for ln in err if "degenerate" in ln]
    assert lines and all(ln.startswith(f"warning: {obj}") for ln in lines), err
    assert not any("warnings.warn" in ln or "main()" in ln for ln in err), err
    assert warnings.showwarning is before        # restored for the caller
