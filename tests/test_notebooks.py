"""Every notebook in notebooks/ runs, top to bottom, on the bundled samples, and what it is
committed with still holds: the numbers printed by its cells tagged ``key`` must come out again,
each within a relative 1e-3 (and 1e-6 absolute, for numbers near 0) of the committed one.

The notebooks are committed with their outputs, so that the figures show where the repository
is read. Refresh them after a change with ``python tests/test_notebooks.py`` (it executes each
one and writes it back, without the kernel's warnings on stderr).
"""

from __future__ import annotations

import copy
import math
import re
import sys
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((Path(__file__).resolve().parent.parent / "notebooks").glob("*.ipynb"))
#: how far a re-executed key number may lie from the committed one
RELATIVE, ABSOLUTE = 1e-3, 1e-6
NUMBER = re.compile(r"[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?")


def executed(path: Path):
    """The notebook at ``path``, executed in its folder, without its stderr outputs."""
    notebook = nbformat.read(path, as_version=4)
    NotebookClient(notebook, timeout=600, kernel_name="python3",
                   resources={"metadata": {"path": str(path.parent)}}).execute()
    for cell in notebook.cells:
        if cell.cell_type == "code":
            cell.outputs = [o for o in cell.outputs
                            if not (o.get("output_type") == "stream" and o.get("name") == "stderr")]
    return notebook


def key_numbers(notebook) -> list[list[float]]:
    """Per cell tagged ``key``: the numbers of its printed text and text results."""
    found = []
    for cell in notebook.cells:
        if cell.cell_type != "code" or "key" not in cell.metadata.get("tags", []):
            continue
        text = ""
        for output in cell.get("outputs", []):
            if output.get("output_type") == "stream" and output.get("name") == "stdout":
                text += output["text"]
            elif output.get("output_type") == "execute_result":
                text += output["data"].get("text/plain", "")
        found.append([float(v) for v in NUMBER.findall(text)])
    return found


def stale(committed, fresh) -> list[str]:
    """What differs between two notebooks' key numbers (empty: nothing)."""
    old, new = key_numbers(committed), key_numbers(fresh)
    if len(old) != len(new):
        return [f"{len(old)} key cells committed, {len(new)} now"]
    problems = []
    for k, (a, b) in enumerate(zip(old, new)):
        if len(a) != len(b):
            problems.append(f"key cell {k}: {len(a)} numbers committed, {len(b)} now")
            continue
        problems += [f"key cell {k}, number {i}: committed {x!r}, now {y!r}"
                     for i, (x, y) in enumerate(zip(a, b))
                     if not math.isclose(x, y, rel_tol=RELATIVE, abs_tol=ABSOLUTE)]
    return problems


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs_and_its_committed_numbers_hold(path):
    committed = nbformat.read(path, as_version=4)
    notebook = executed(path)
    errors = [o for c in notebook.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if o.get("output_type") == "error"]
    assert not errors
    numbers = key_numbers(committed)
    assert numbers and all(numbers), f"{path.name}: committed without its key outputs"
    assert not stale(committed, notebook), (f"{path.name} is stale (refresh it: python "
                                            f"tests/test_notebooks.py): {stale(committed, notebook)}")


def test_a_committed_output_edited_by_hand_is_found_stale():
    committed = nbformat.read(NOTEBOOKS[0], as_version=4)
    edited = copy.deepcopy(committed)
    cell = next(c for c in edited.cells
                if c.cell_type == "code" and "key" in c.metadata.get("tags", []))
    output = next(o for o in cell.outputs if o.get("output_type") == "stream")
    first = NUMBER.search(output["text"])
    value = float(first.group())
    output["text"] = (output["text"][:first.start()] + repr(value * 1.01 + 1)
                      + output["text"][first.end():])
    assert not stale(committed, committed)
    assert stale(committed, edited) == [f"key cell 0, number 0: committed {value!r}, "
                                        f"now {value * 1.01 + 1!r}"]


def test_every_notebook_is_committed_with_its_figures():
    for path in NOTEBOOKS:
        notebook = nbformat.read(path, as_version=4)
        images = [o for c in notebook.cells if c.cell_type == "code" for o in c.outputs
                  if "image/png" in o.get("data", {})]
        assert images, f"{path.name}: committed without its figures"


if __name__ == "__main__":  # refresh the committed outputs
    for path in NOTEBOOKS if len(sys.argv) == 1 else map(Path, sys.argv[1:]):
        nbformat.write(executed(path), path)
        print(f"refreshed {path}")
