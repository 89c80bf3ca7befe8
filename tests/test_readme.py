"""Every ```python snippet of README.md runs, on the CPU (doctest-style: each in a fresh namespace,
in order; an ``assert`` in a snippet is its check). Bash snippets are not run."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
SNIPPETS = re.findall(r"^```python\n(.*?)^```", README.read_text(), flags=re.S | re.M)


def test_readme_has_python_snippets():
    assert SNIPPETS, "README.md has no ```python snippet"


@pytest.mark.parametrize("index", range(len(SNIPPETS)))
def test_readme_python_snippet_runs(index, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)  # a snippet that writes files writes them here
    code = compile(SNIPPETS[index], f"README.md python snippet {index + 1}", "exec")
    exec(code, {"__name__": f"readme_snippet_{index + 1}"})


def test_subpackages_are_attributes_imported_on_first_use():
    import subprocess
    import sys

    code = ("import sys, livip3d; lazy = [m for m in ('livip3d.models', 'livip3d.metrics', 'livip3d.nn') "
            "if m in sys.modules]; livip3d.models.build_model; livip3d.nn.Voxelization; "
            "livip3d.metrics.end_to_end_metrics; print(lazy, 'models' in dir(livip3d))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=README.parent).stdout
    assert out.split() == ["[]", "True"]
