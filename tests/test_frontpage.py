"""The README and docs/ as a newcomer uses them: the code runs as written, the commands are valid,
the links resolve, and what the README promises (errors, extras, image sizes) is what happens."""
import re
import shlex
from pathlib import Path

import pytest

import torch_restcv as trc
from torch_restcv.testing.checkout import SHARED_SCENES, missing_shared

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
DOCS = sorted((REPO / "docs").glob("*.md"))


def _blocks(path: Path, lang: str) -> list[str]:
    return re.findall(rf"^```{lang}\n(.*?)^```", path.read_text(), flags=re.S | re.M)


def _commands(path: Path) -> list[tuple[list[str], str]]:
    """``torch-restcv ...`` command lines of the bash blocks: (argv after the program name, comment)."""
    out = []
    for block in _blocks(path, "bash"):
        for line in block.splitlines():
            code, _, comment = line.partition("#")
            for part in code.split("&&"):
                argv = shlex.split(part)
                if argv and argv[0] == "torch-restcv":
                    out.append((argv[1:], comment.strip()))
    return out


@pytest.mark.slow  # about 10 s on a quiet machine (the tour renders 6 frames and a 64-spp reference)
def test_readme_tour_runs_as_written(tmp_path, monkeypatch):
    """The API tour, executed verbatim in an empty folder (it must create what it writes into)."""
    blocks = _blocks(README, "python")
    assert blocks, "README has no python block"
    monkeypatch.chdir(tmp_path)
    ns: dict = {}
    for code in blocks:
        exec(compile(code, str(README), "exec"), ns)
    assert (tmp_path / "out" / "tour.exr").is_file() and (tmp_path / "out" / "tour.png").is_file()
    from torch_restcv.io import read_exr

    layers = read_exr(tmp_path / "out" / "tour.exr")
    assert {"color", "albedo", "normal", "depth", "motion"} <= set(layers)
    assert layers["color"].shape == (64, 64, 3) and layers["color"].mean() > 0


@pytest.mark.parametrize("doc", ["differentiability.md"])
def test_docs_python_examples_run(doc, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for code in _blocks(REPO / "docs" / doc, "python"):
        exec(compile(code, doc, "exec"), {})


def _check_command(argv: list[str], comment: str, cwd: Path) -> None:
    from torch_restcv.batch import expand_batch, is_batch_file
    from torch_restcv.cli import build_parser
    from torch_restcv.jobs import load_job

    args = build_parser().parse_args(argv)
    if args.command in ("render", "reference"):
        config = cwd / args.config
        if is_batch_file(config):
            jobs, _ = expand_batch(config, args.set)
            assert jobs and all(j.error is None for j in jobs), [j.error for j in jobs]
            return
        job = load_job(config, args.set)
        size = re.search(r"\b(\d+)x(\d+)\b", comment)
        if size:  # the size a comment promises is the size the job renders
            assert (job.render.width, job.render.height) == tuple(map(int, size.groups())), (argv, comment)
        if args.command == "reference" and args.spp is not None:
            assert args.spp >= 1
    elif args.command == "dataset":
        from torch_restcv.dataset import load_dataset_config

        load_dataset_config(cwd / args.config, args.set)


def test_readme_and_docs_commands_are_valid():
    """Every `torch-restcv render|reference|dataset` line parses and its job validates (nothing renders)."""
    cmds = [c for p in [README] + DOCS for c in _commands(p)]
    assert any(a[0] == "render" for a, _ in cmds) and any(a[0] == "dataset" for a, _ in cmds)
    cmds = [(a, c) for a, c in cmds if a[0] in ("render", "reference", "dataset")]
    assert len(cmds) >= 6
    skipped = []
    for argv, comment in cmds:
        if "../shared" in (REPO / argv[1]).read_text() and not SHARED_SCENES.is_dir():
            skipped.append(argv[1])        # checked below, after every command that runs without them
            continue
        _check_command(argv, comment, REPO)
    if skipped:
        missing_shared(f"the shared scenes of {skipped}")


def test_width_example_renders_the_size_it_says(tmp_path):
    """`--set render.width=512` alone used to be the README's example; it gives 512x256. The example sets both."""
    from torch_restcv.jobs import load_job

    (argv, comment), = [c for c in _commands(README) if "render.width=512" in " ".join(c[0])]
    job = load_job(REPO / argv[1], [argv[i + 1] for i, a in enumerate(argv) if a == "--set"])
    assert (job.render.width, job.render.height) == (512, 512) and "512x512" in comment
    assert load_job(REPO / argv[1], ["render.width=512"]).render.height == 256  # documented: height is kept
    assert "Setting `render.width` alone keeps the file's `height`" in README.read_text()


def test_doc_job_example_validates(tmp_path):
    from torch_restcv.jobs import load_job

    (block,) = [b for b in _blocks(REPO / "docs" / "batch.md", "yaml") if "reference_spp" in b]
    p = tmp_path / "job.yaml"
    p.write_text(block)
    job = load_job(p)
    assert job.animation is not None and job.render.spp == 64


def _slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    s = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return s.replace(" ", "-")


def test_links_resolve():
    for page in [README] + DOCS:
        text = page.read_text()
        targets = re.findall(r"\]\(([^)\s]+)\)", text) + re.findall(r'<img src="([^"]+)"', text)
        for t in targets:
            if re.match(r"[a-z]+://", t):
                continue
            path, _, anchor = t.partition("#")
            dest = (page.parent / path).resolve() if path else page
            assert dest.exists(), f"{page.name}: link to {t} does not resolve"
            if anchor:
                heads = [_slug(h) for h in re.findall(r"^#+ (.*)$", dest.read_text(), flags=re.M)]
                assert anchor in heads, f"{page.name}: no heading #{anchor} in {dest.name}"
    linked = set(re.findall(r"\(docs/([\w-]+\.md)", README.read_text()))
    assert {p.name for p in DOCS} <= linked, "every docs/ page is reachable from the README"


def test_readme_lists_the_dev_extra():
    """The README's list of what `pip install -r requirements.txt` brings must be the dev extra."""
    pyproject = (REPO / "pyproject.toml").read_text()
    dev = re.search(r"^dev = \[(.*?)\]", pyproject, flags=re.S | re.M).group(1)
    names = [re.split(r"[<>=!~\[ ]", n.strip().strip('"'))[0] for n in dev.split(",") if n.strip()]
    assert len(names) >= 8
    para = re.search(r"`requirements.txt` pins.*?\n\n", README.read_text(), flags=re.S).group(0)
    missing = [n for n in names if n not in para]
    assert not missing, f"README does not list {missing} of the dev extra"


def test_readme_keeps_the_two_commands():
    text = README.read_text()
    assert "pip install -r requirements.txt && torch-restcv render configs/cornell_box.yaml" in text
    assert "\npython -m pytest -q tests\n" in text


def test_unknown_builtin_variant_is_a_config_error():
    with pytest.raises(trc.ConfigError, match="shiny"):
        trc.scenes.cornell_box("shiny")


def test_cited_tests_exist():
    """`tests/test_x.py::test_name` and `test_x.py::test_name` citations name real test functions."""
    cited = {m for p in [README] + DOCS for m in re.findall(r"(test_\w+\.py)::(test_\w+)", p.read_text())}
    assert len(cited) >= 5
    for module, name in cited:
        assert re.search(rf"^def {name}\(", (REPO / "tests" / module).read_text(), flags=re.M), f"{module}::{name}"


def test_named_repository_files_exist():
    """Every `scripts/...`, `configs/...`, `examples/...`, `tests/...` file the pages name exists."""
    pat = r"\b((?:scripts|configs|examples|tests)/[\w/.-]+\.(?:py|yaml|md))"
    named = {m for p in [README] + DOCS for m in re.findall(pat, p.read_text())}
    assert len(named) >= 10
    missing = sorted(f for f in named if not (REPO / f).exists())
    assert not missing, missing
