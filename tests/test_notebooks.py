"""Every notebook in notebooks/ runs in a fresh kernel, is saved with outputs, and cleans up.

Each notebook executes top to bottom, is saved with its outputs, and leaves no temporary files
behind.

The kernel is the interpreter running the tests (jupyter_client starts ``sys.executable`` for the
``python3`` kernel), with the repository root first on ``PYTHONPATH`` so that it imports this
checkout's ``torchcranio`` (the same package as ``pip install -e .`` gives). Its temporary folder
is a fresh, otherwise empty one: after the run it must be empty again.

To refresh the saved outputs after editing a notebook::

    python tests/test_notebooks.py            # every notebook
    python tests/test_notebooks.py quickstart # one
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = ROOT / "notebooks"
# Notebook → text its outputs must contain (beside the asserts in its own cells).
CHECKS = {
    "quickstart": ["max |torch - onnxruntime|", "done 5"],
    "head_prior_network": ["fit_landmarks_2d", "max |onnxruntime - torch|"],
    "clinical_assessment": ["mean D pre (SD)", "strong post"],
    "onnx_deployment": ["torch imported: False"],
    "building_from_scans": ["resumed: the same model"],
}
EXPECTED = list(CHECKS)
TIMEOUT_S = 240  # per cell; the whole of a notebook takes seconds


def _kernel_env(tmp: Path, ci: bool) -> dict[str, str]:
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
    return {
        **os.environ,
        "PYTHONPATH": path,
        "TMPDIR": str(tmp),
        "TEMP": str(tmp),
        "TMP": str(tmp),
        # Small problems on a shared machine: one thread per kernel, no display.
        "OMP_NUM_THREADS": "1",
        "MKL_NUM_THREADS": "1",
        "MPLBACKEND": "Agg",
        "PYDEVD_DISABLE_FILE_VALIDATION": "1",
        # CI size: a notebook may skip a cell that costs tens of seconds (torch.compile).
        "TORCHCRANIO_NOTEBOOK_CI": "1" if ci else "",
    }


def execute(path: Path, tmp: Path, ci: bool = True):
    """Run the notebook at ``path`` in a fresh kernel whose temporary folder is ``tmp``.

    Args:
        path: an ``.ipynb`` file.
        tmp: an existing folder, the kernel's ``TMPDIR``.
        ci: run at CI size (``TORCHCRANIO_NOTEBOOK_CI=1``); False for the saved copies.

    Returns:
        The executed notebook (an ``nbformat.NotebookNode``), its outputs filled in.
    """
    import nbformat
    from nbclient import NotebookClient

    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(
        nb,
        timeout=TIMEOUT_S,
        kernel_name="python3",
        resources={"metadata": {"path": str(path.parent)}},
    )
    client.execute(env=_kernel_env(tmp, ci))
    return nb


def _outputs_text(nb) -> str:
    parts = []
    for cell in nb.cells:
        for out in cell.get("outputs", []):
            parts.append(out.get("text", "") or str(out.get("data", {}).get("text/plain", "")))
    return "\n".join(parts)


def _left_behind(tmp: Path) -> list[str]:
    # onnxruntime (not the notebook) keeps a small session marker ".ses" in the temporary folder.
    return sorted(p.name for p in tmp.iterdir() if p.name != ".ses")


def test_every_notebook_is_listed():
    """The list above names every notebook of the folder."""
    assert sorted(p.stem for p in NOTEBOOKS.glob("*.ipynb")) == sorted(EXPECTED)


@pytest.mark.parametrize("name", EXPECTED)
def test_notebook_is_saved_with_outputs(name):
    """The saved copy comes from one clean top-to-bottom run."""
    nbformat = pytest.importorskip("nbformat")
    nb = nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code, "a notebook without code"
    # Saved after a clean top-to-bottom run: counts 1, 2, 3, ... and no error output.
    assert [c.execution_count for c in code] == list(range(1, len(code) + 1))
    assert all(o.output_type != "error" for c in code for o in c.outputs)
    assert any(c.outputs for c in code)


@pytest.mark.parametrize("name", EXPECTED)
def test_notebook_executes_and_cleans_up(name, tmp_path):
    """The notebook runs without error, prints its checks and removes what it wrote."""
    pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    pytest.importorskip("nbformat")
    nb = execute(NOTEBOOKS / f"{name}.ipynb", tmp_path)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert all(o.output_type != "error" for c in code for o in c.outputs)
    text = _outputs_text(nb)
    missing = [needle for needle in CHECKS[name] if needle not in text]
    assert not missing, f"{name}: outputs lack {missing}"
    # Clean-up: whatever the notebook wrote under its temporary folder is gone (the kernel's own
    # runtime files are not under TMPDIR).
    left = _left_behind(tmp_path)
    assert left == [], f"{name}: left behind {left}"


def _save(names: list[str]) -> None:
    import nbformat

    for name in names or EXPECTED:
        path = NOTEBOOKS / f"{name}.ipynb"
        with tempfile.TemporaryDirectory() as tmp:
            nb = execute(path, Path(tmp), ci=False)
            left = _left_behind(Path(tmp))
        if left:
            raise SystemExit(f"{name}: left behind {left}")
        nbformat.write(nb, path)
        print(f"saved {path.relative_to(ROOT)}")


if __name__ == "__main__":
    _save(sys.argv[1:])
