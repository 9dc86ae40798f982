"""The package's structure: imports follow the layers written in ``echomark/__init__.py``, no
import cycle, and the facts of ``echomark.schema`` are not defined a second time."""

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "echomark"

#: module prefix -> layer (see the package docstring); a module may import only from layers
#: below its own, or from its own package
LAYERS = {
    "echomark.errors": 1, "echomark.schema": 1, "echomark._version": 1, "echomark._timing": 1,
    "echomark._threads": 1, "echomark._runs": 1, "echomark._cluster": 1, "echomark._json": 1,
    "echomark.sensor": 2,
    "echomark.dsp": 3, "echomark.features": 3,
    "echomark.frontend": 4, "echomark.simulate": 4,
    "echomark.inference": 5,
    "echomark.detect": 6, "echomark.dataset": 6, "echomark.plotting": 6,
    "echomark.models": 7, "echomark.demo": 7, "echomark.localize": 7, "echomark.ros2": 7,
    "echomark.stream": 8,
    "echomark.cli": 9, "echomark.__main__": 9, "echomark": 9,
}


def _layer(module: str) -> tuple[str, int]:
    best = max((k for k in LAYERS if module == k or module.startswith(k + ".")), key=len)
    return best, LAYERS[best]


def _modules():
    for path in sorted(SRC.rglob("*.py")):
        rel = path.relative_to(SRC.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        yield ".".join(parts), path


def _imports(module: str, path: Path):
    """Every echomark module imported by ``module`` (at any depth of its code)."""
    tree = ast.parse(path.read_text())
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.startswith("echomark"):
                names = [a.name for a in node.names]
                yield node.lineno, target, names
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("echomark"):
                    yield node.lineno, a.name, []


def test_every_module_has_a_layer():
    # the bare "echomark" entry is the package face: any other module it is the best match for is unlisted
    unlisted = [module for module, _ in _modules() if module != "echomark" and _layer(module)[0] == "echomark"]
    assert not unlisted, f"add these to LAYERS (and to the package docstring's list): {unlisted}"


def test_no_module_imports_from_a_layer_above_its_own():
    bad = []
    for module, path in _modules():
        own_pkg, own = _layer(module)
        for line, target, names in _imports(module, path):
            # "from echomark import X" / "from .. import X": X is a module (or a name of the face)
            targets = [f"{target}.{n}" for n in names] if target == "echomark" and names else [target]
            for t in targets:
                pkg, layer = _layer(t)
                same_layer_elsewhere = layer == own and pkg != own_pkg and own not in (1, 9)
                if layer > own or same_layer_elsewhere:
                    bad.append(f"{path.relative_to(SRC.parent)}:{line}: {module} (layer {own}) imports {t} "
                               f"(layer {layer})")
    assert not bad, "\n".join(bad)


def test_importing_the_sensor_layer_loads_nothing_above_it():
    code = ("import sys, echomark.sensor, echomark.dsp, echomark.features; "
            "print(sorted(m for m in sys.modules if m.startswith('echomark.')))")
    loaded = eval(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
    above = [m for m in loaded if _layer(m)[1] > 3]
    assert not above, above
    # and the package face loads the detector only when asked for it
    code = "import sys, echomark; print('echomark.detect' in sys.modules, echomark.Detector.__module__)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "echomark.detect"]


@pytest.mark.parametrize("pattern, home", [
    (r"^\s*EMPTY\s*=", "schema.py"),
    (r"^\s*N_CLASSES\s*=", "schema.py"),
    (r"^\s*ORIENTATION_SCALE_DEG\s*=", "schema.py"),
    (r"^\s*(LABEL_RANGE_M|LABEL_ANGLE_DEG)\s*=", "schema.py"),
    (r"^\s*CLASS_NAMES\s*(:[^=]*)?=", "schema.py"),
    (r"^\s*__version__\s*=", "_version.py"),
    (r"^\s*FS_RANGE_HZ\s*=", "schema.py"),
])
def test_each_fact_is_defined_once(pattern, home):
    where = [str(p.relative_to(SRC)) for _, p in _modules() if re.search(pattern, p.read_text(), re.M)]
    assert where == [home], where


def test_no_bare_class_counts_or_orientation_scale_in_the_code():
    # the numbers of the schema written out (10 for empty, 11 classes, 60 deg) outside it
    offenders = []
    for module, path in _modules():
        if path.name in ("schema.py",):
            continue
        for k, line in enumerate(path.read_text().splitlines(), 1):
            code = line.split("#")[0]
            if '"""' in line or code.strip().startswith((">>>", "...")):
                continue
            if re.search(r"minlength=11|== 10\b|!= 10\b|\b11\)|/ 60\.0|\* 60\.0|get\(\"orientation_scale_deg\", 60", code):
                offenders.append(f"{path.relative_to(SRC)}:{k}: {line.strip()}")
    assert not offenders, "\n".join(offenders)


def test_every_input_error_says_how_to_fix_it():
    """An InputError is for the user: each one gives a fix (its second argument or ``fix=``)."""
    missing = []
    for module, path in _modules():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "InputError":
                if not (len(node.args) >= 2 or any(k.arg == "fix" for k in node.keywords)):
                    missing.append(f"{path.relative_to(SRC)}:{node.lineno}")
    assert not missing, missing


def test_there_is_one_onnx_session_factory():
    users = [str(p.relative_to(SRC)) for _, p in _modules() if "InferenceSession(" in p.read_text()]
    assert users == ["inference.py"], users
