"""Docs are code: every ``bash`` and ``python`` block of the README and of docs/*.md runs here.

``bash`` lines run through ``echomark.cli.main`` in this process (installation lines and the
test command itself are skipped); ``python`` blocks are executed in order, sharing one
namespace per document. Each document runs in a fresh folder holding the example files its
snippets name (``m1.bin``, ``scene.bin``, ...), written by ``echomark example``. The tutorial
runs top to bottom on the small preset, as a new user would run it.
"""

import re
import shlex
from pathlib import Path

import pytest

from echomark.cli import main

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
#: not run here: installing, and running the test suite from inside itself
SKIP = ("python3 -m venv", "pip install", ". .venv/bin/activate", "python -m pytest")
#: files the snippets name as examples of a user's own recordings
EXAMPLE_FILES = ("m1.bin", "m2.h5", "scan.npy", "scene.bin", "measurement.bin")


def blocks(path: Path):
    """``(language, code)`` of each fenced block, in order."""
    return [(m.group(1), m.group(2)) for m in re.finditer(r"```(\w*)\n(.*?)```", path.read_text(), re.S)]


def commands(code: str):
    """The shell commands of a bash block: comments dropped, ``&&`` chains split."""
    for line in code.splitlines():
        line = re.sub(r"\s+#.*$", "", line).strip()
        if not line or line.startswith("#"):
            continue
        for part in line.split("&&"):
            part = part.strip()
            if part and not part.startswith(SKIP):
                yield part


def run_document(path: Path, workdir: Path, capsys) -> int:
    """Run every snippet of one document in ``workdir``; returns how many ran."""
    namespace: dict = {"__name__": f"doc_{path.stem}"}
    ran = 0
    for lang, code in blocks(path):
        if lang == "bash":
            for cmd in commands(code):
                argv = shlex.split(cmd)
                assert argv[0] == "echomark", f"{path.name}: only echomark commands can run here: {cmd}"
                rc = main(argv[1:])
                out = capsys.readouterr()
                assert rc == 0, f"{path.name}: `{cmd}` exited {rc}: {out.err[-2000:]}"
                ran += 1
        elif lang == "python":
            exec(compile(code, f"{path.name} (python block)", "exec"), namespace)
            capsys.readouterr()
            ran += 1
    return ran


@pytest.fixture()
def workdir(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    for name in EXAMPLE_FILES:
        assert main(["example", name]) == 0
    capsys.readouterr()
    return tmp_path


#: documents whose snippets run drives or live streams (tens of seconds): outside the fast subset
SLOW_DOCS = ("localize.md", "stream.md")


@pytest.mark.parametrize("doc", [pytest.param(d, marks=pytest.mark.slow) if d.name in SLOW_DOCS else d
                                 for d in DOCS if d.name != "tutorial.md"], ids=lambda d: d.name)
def test_every_snippet_of_the_document_runs(doc, workdir, capsys):
    run_document(doc, workdir, capsys)


@pytest.mark.slow
def test_the_tutorial_runs_top_to_bottom_on_the_small_preset(tmp_path, monkeypatch, capsys):
    workdir = tmp_path  # empty, as on a fresh clone: the tutorial makes every file it uses
    monkeypatch.chdir(workdir)
    n = run_document(ROOT / "docs" / "tutorial.md", workdir, capsys)
    assert n >= 15  # every step ran: demo, simulate, dataset, train, evaluate, detect
    for made in ("echomark-demo.png", "energyscape.png", "small.h5", "runs/cls/model.onnx", "runs/ori/model.onnx",
                 "report-cls/report.md", "report-ori/orientation.png", "detections.png"):
        assert (workdir / made).stat().st_size > 0, made


def test_the_readme_command_synopsis_matches_the_parser():
    """Every option of every command is in the README's synopsis, and the synopsis invents none."""
    import argparse

    from echomark.cli import build_parser

    text = (ROOT / "README.md").read_text()
    synopsis = text[text.index("## Command line"):]
    synopsis = synopsis[synopsis.index("```"):]
    synopsis = synopsis[3:synopsis.index("```", 3)]
    entries: dict[str, set] = {}
    current = None
    for line in synopsis.splitlines():
        m = re.match(r"echomark (dataset build|\w[\w-]*)", line.strip())
        if m:
            current = m.group(1)
        if current:
            entries.setdefault(current, set()).update(re.findall(r"(--[a-z][a-z0-9-]*)", line.split("  #")[0]))
    parser = build_parser()
    subs = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices
    mismatches = []
    for name, sub in subs.items():
        if name == "dataset":
            sub = next(a for a in sub._actions if isinstance(a, argparse._SubParsersAction)).choices["build"]
            name = "dataset build"
        options = {o for a in sub._actions for o in a.option_strings if o.startswith("--") and o != "--help"}
        documented = entries.get(name, set())
        if options != documented:
            mismatches.append(f"{name}: only in --help {sorted(options - documented)}, "
                              f"only in the README {sorted(documented - options)}")
    assert not mismatches, "\n".join(mismatches)


@pytest.mark.slow
def test_the_api_reference_builds_for_every_public_module(tmp_path):
    import importlib.util
    import warnings

    spec = importlib.util.spec_from_file_location("api_docs", ROOT / "scripts" / "api_docs.py")
    api_docs = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(api_docs)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a docstring pdoc cannot parse, or a broken import, fails here
        modules = api_docs.build(tmp_path)
    for name in ("echomark.frontend", "echomark.inference", "echomark.schema", "echomark.dsp.sidelobes",
                 "echomark.sensor.pdm_file", "echomark.simulate.sigma_delta", "echomark.models.train"):
        assert name in modules
        page = tmp_path / (name.replace(".", "/") + ".html")
        assert page.stat().st_size > 2000, name
    assert "PeakConfig" in (tmp_path / "echomark/dsp/peaks.html").read_text()
