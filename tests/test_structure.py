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
    "echomark.errors": 1, "echomark.schema": 1, "echomark.catalogue": 1, "echomark._version": 1, "echomark._timing": 1,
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
    (r"^\s*DEFAULT_TEMPERATURE_C\s*=", "schema.py"),
    (r"^\s*PAPER_CUT\s*=", "catalogue.py"),
    (r"^\s*DISH_RADII_MM\s*(:[^=]*)?=", "schema.py"),
    (r"^\s*class DishShape\b", "catalogue.py"),
    # strict: once the sensor layer imports these from the schema, this passes and the mark must go
    (r"^\s*(PDM_FS_HZ|PCM_FS_HZ|AIR_TEMPERATURE_C)\s*=", "schema.py"),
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


#: files that still write a shared fact of the schema (the sensor's 450 kHz / 4.5 MHz, the default
#: 20 degC air) as a number; each is to import it instead. Only ever remove names from this list.
FACT_LITERALS_PENDING = {
    "features/gammatone.py", "frontend.py", "inference.py",
    "localize/rendered.py", "models/train.py", "ros2/mcap_log.py", "sensor/call.py",
    "sensor/recording.py", "simulate/po.py", "simulate/points.py", "simulate/propagation.py",
    "simulate/scene.py", "simulate/target_strength.py", "stream/live.py", "stream/ros2_node.py",
}


def _fact_literals(path: Path):
    """(line, text) where ``path`` writes a sample rate of the sensor or the default air as a number."""
    text = path.read_text()
    lines = text.splitlines()
    tree = ast.parse(text)
    air_defaults = set()  # 20 as the default of a parameter named for the temperature
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            a = node.args
            pos = a.posonlyargs + a.args
            pairs = list(zip(pos[len(pos) - len(a.defaults):], a.defaults)) + list(zip(a.kwonlyargs, a.kw_defaults))
            air_defaults.update(id(d) for arg, d in pairs if d is not None and "temp" in arg.arg.lower())
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and type(node.value) in (int, float):
            line = lines[node.lineno - 1]
            air = node.value == 20 and (id(node) in air_defaults or "temperature" in line.lower())
            if node.value in (450e3, 4.5e6) or air:
                yield node.lineno, line.strip()


def test_the_sensor_rates_and_the_default_air_are_written_once():
    offenders = {}
    for _, path in _modules():
        rel = str(path.relative_to(SRC))
        if rel != "schema.py":
            for line, text in _fact_literals(path):
                offenders.setdefault(rel, []).append(f"{rel}:{line}: {text}")
    new = [hit for rel, hits in sorted(offenders.items()) if rel not in FACT_LITERALS_PENDING for hit in hits]
    assert not new, "import these from echomark.schema (PCM_FS_HZ, PDM_FS_HZ, DEFAULT_TEMPERATURE_C):\n" + \
        "\n".join(new)


#: The run-time line: what runs on the robot (detecting, streaming, logging ROS 2 messages,
#: localising on recorded drives) imports nothing of the simulator or the training code, at any
#: depth of its code, so that a robot runs without them. These packages are run time ...
RUN_TIME = ("echomark.frontend", "echomark.inference", "echomark.detect", "echomark.ros2", "echomark.stream",
            "echomark.localize")
#: ... except these simulator tools kept beside the code they drive (a simulated sensor on a TCP
#: port; the localisation demo's rendered drives), which may import the simulator ...
SIMULATOR_TOOLS = ("echomark.stream.sensor_sim", "echomark.localize.rendered")
#: ... and the package faces, which may re-export a tool (whose own simulator imports then stay
#: inside its functions: importing the face loads no simulator, see below)
FACES = ("echomark.stream", "echomark.localize")
#: what run time may not import: the simulator, datasets, training, the demo and the CLI ...
RESEARCH = ("echomark.simulate", "echomark.dataset", "echomark.models", "echomark.demo", "echomark.cli")
#: ... nor, outside a face, the tools
NOT_RUN_TIME = (*RESEARCH, *SIMULATOR_TOOLS)


def _within(module: str, prefixes) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


def _run_time_modules():
    return [(m, p) for m, p in _modules() if _within(m, RUN_TIME) and not _within(m, SIMULATOR_TOOLS)]


def test_run_time_imports_nothing_of_the_simulator():
    bad = []
    for module, path in _run_time_modules():
        if module in FACES:
            continue
        for line, target, names in _imports(module, path):
            targets = [target] + [f"{target}.{n}" for n in names]  # "from ..localize import rendered"
            if any(_within(t, NOT_RUN_TIME) for t in targets):
                bad.append(f"{path.relative_to(SRC.parent)}:{line}: {module} imports {target} {names or ''}")
    assert not bad, "run-time code must not import the simulator or research code:\n" + "\n".join(bad)


def test_importing_run_time_code_loads_no_simulator():
    modules = [m for m, _ in _run_time_modules()]
    assert {"echomark.detect", "echomark.ros2.messages", "echomark.stream.live", "echomark.localize.backend",
            "echomark.localize.recorded"} <= set(modules)
    code = (f"import importlib, sys; [importlib.import_module(m) for m in {modules!r}]; "
            "print(sorted(m for m in sys.modules if m.startswith('echomark.')))")
    loaded = eval(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
    assert not [m for m in loaded if _within(m, RESEARCH)]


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
