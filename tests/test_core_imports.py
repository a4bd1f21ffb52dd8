"""Imports point inward: the core imports numpy, numba and the standard library only, reads
no clock and uses no global random state."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

CORE = [
    "hqm_twin.twin.errors",
    "hqm_twin.twin.messages",
    "hqm_twin.twin.hqm",
    "hqm_twin.twin._kernel",
    "hqm_twin.twin.b64",
    "hqm_twin.twin.forecast",
    "hqm_twin.twin.trainer",
    "hqm_twin.twin.policy",
    "hqm_twin.twin.snapshot",
    "hqm_twin.twin.core",
    "hqm_twin.twin.config_file",
]
ADAPTERS = ["zenoh", "mcap", "rerun", "libsumo", "traci", "sumolib", "jsonschema", "hypothesis"]
ROOT = Path(__file__).resolve().parents[1]


def test_core_pulls_in_no_adapter() -> None:
    code = (
        "import sys, json\n"
        "import numpy, numba\n"
        "base = set(sys.modules)\n"
        f"for m in {CORE!r}: __import__(m)\n"
        "print(json.dumps([sorted(sys.modules), sorted(base)]))\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True
    )
    mods, numba_own = json.loads(r.stdout)
    for m in CORE:
        assert m in mods
    bad = sorted({m.split(".")[0] for m in mods} & set(ADAPTERS))
    assert bad == [], f"core modules import adapters: {bad}"
    # every top-level package loaded is numpy, numba (with llvmlite), ours or the stdlib
    # (plus interpreter/packaging shims: the editable-install finder, cython runtime helpers)
    # (what numba itself loads, e.g. scipy when it is installed, is numba's, not the core's)
    others = {m.split(".")[0] for m in set(mods) - set(numba_own)} - set(sys.stdlib_module_names)
    others -= {"numpy", "numba", "llvmlite", "hqm_twin", "__main__", "_distutils_hack"}
    others = {m for m in others if not m.startswith(("__editable__", "_cython", "cython_"))}
    assert others == set(), others
    ours = {m for m in mods if m.startswith("hqm_twin.")}
    assert ours == {*CORE, "hqm_twin.twin"}, ours


def _sources() -> list[tuple[str, Path]]:
    return [(m, ROOT / "twin" / (m.rsplit(".", 1)[1] + ".py")) for m in CORE]


@pytest.mark.parametrize(("mod", "path"), _sources(), ids=CORE)
def test_core_imports_only_numpy_numba_stdlib(mod: str, path: Path) -> None:
    tree = ast.parse(path.read_text())
    stdlib = set(sys.stdlib_module_names)
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: inside twin
                continue
            names = [node.module or ""]
        else:
            continue
        for name in names:
            top = name.split(".")[0]
            assert top in stdlib | {"numpy", "numba", "hqm_twin", "__future__"}, (mod, name)
            if top == "hqm_twin":
                assert name in CORE or name == "hqm_twin.twin", f"{mod} imports adapter {name}"


FORBIDDEN_CALLS = {
    ("time", "time"),
    ("time", "time_ns"),
    ("time", "monotonic"),
    ("time", "perf_counter"),
    ("datetime", "now"),
    ("datetime", "utcnow"),
    ("datetime", "today"),
    ("random", "seed"),
    ("random", "random"),
}


@pytest.mark.parametrize(("mod", "path"), _sources(), ids=CORE)
def test_no_clock_no_global_rng(mod: str, path: Path) -> None:
    src = path.read_text()
    tree = ast.parse(src)
    for node in ast.walk(tree):
        if isinstance(node, ast.Import | ast.ImportFrom):
            names = [a.name for a in node.names] + [getattr(node, "module", None) or ""]
            assert not {"time", "datetime", "random"} & {n.split(".")[0] for n in names}, (
                mod,
                names,
            )
        if not isinstance(node, ast.Call):
            continue
        f = node.func
        if isinstance(f, ast.Attribute):
            base = f.value
            base_name = (
                base.id
                if isinstance(base, ast.Name)
                else base.attr
                if isinstance(base, ast.Attribute)
                else ""
            )
            assert (base_name, f.attr) not in FORBIDDEN_CALLS, (mod, ast.unparse(node))
            # np.random.<anything but Generator/SeedSequence/PCG64 constructors>: global state
            if ast.unparse(base) in ("np.random", "numpy.random"):
                assert f.attr in {"Generator", "SeedSequence", "PCG64"}, (mod, ast.unparse(node))
    for text in ("time.time", "datetime.now", "np.random.seed", "default_rng()"):
        assert text not in src, (mod, text)
