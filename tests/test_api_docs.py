"""docs/api.md, the declared Python API: every example in it runs, and every function it lists
documents its Parameters and Returns (numpydoc)."""

from __future__ import annotations

import importlib
import inspect
import os
import re
import shutil
from pathlib import Path

import pytest

PROJECT = Path(__file__).resolve().parents[1]
API = PROJECT / "docs" / "api.md"


def api_functions():
    """[(module, name)] from the table of docs/api.md."""
    out = []
    for line in API.read_text().splitlines():
        m = re.match(r"\| (`.+?`) \| `([\w.]+)` \|", line)
        if m:
            for name in re.findall(r"`(\w+)\(", m.group(1)):
                out.append((m.group(2), name))
    return out


def test_the_api_table_names_the_functions_a_script_calls():
    names = {n for _, n in api_functions()}
    assert {"reconstruct_viewset", "fit_points", "plan_grasps", "read_views", "write_views", "read_superquadric",
            "superquadric_document", "read_cloud", "write_ply", "read_gripper", "read_grasps", "read_truth"} <= names


@pytest.mark.parametrize("module, name", api_functions())
def test_each_api_function_documents_its_parameters_and_returns(module, name):
    fn = getattr(importlib.import_module(module), name)
    doc = inspect.getdoc(fn) or ""
    for section in ("Parameters", "Returns"):
        assert re.search(rf"^{section}\n-{{{len(section)}}}$", doc, re.M), f"{module}.{name}: no numpydoc {section}"
    for p in inspect.signature(fn).parameters:   # every argument is described
        assert re.search(rf"^{p}( :|$)", doc, re.M), f"{module}.{name}: argument {p} not described"


def test_the_examples_run(tmp_path, capsys):
    blocks = re.findall(r"```python\n(.*?)```", API.read_text(), re.S)
    assert len(blocks) >= 7
    shutil.copytree(PROJECT / "sample_data", tmp_path / "sample_data")
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        for i, code in enumerate(blocks):
            exec(compile(code, f"docs/api.md example {i + 1}", "exec"), {"__name__": f"api_example_{i}"})
            out = capsys.readouterr().out
            assert out.strip(), f"example {i + 1} printed nothing"
    finally:
        os.chdir(cwd)
