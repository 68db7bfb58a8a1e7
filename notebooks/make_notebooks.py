"""Write the three example notebooks (``01_quickstart``, ``02_ambiguity``, ``03_budget``) from Python source.

The ``.ipynb`` files are the product; this script is their source, so edit the cells here and run
``python notebooks/make_notebooks.py`` (``--check`` exits 1 when a committed notebook differs from what
it would write). Notebooks are written without outputs. The cell sources live in
``notebooks/_cells_*.py`` modules next to this file (one per notebook) to keep each file short.

Every notebook imports ``focusgs_warp`` only (no Warp kernels), runs on CPU in well under a minute at
112x200, and writes only to ``$FOCUSGS_NOTEBOOK_OUT/<notebook>/`` or a fresh temp folder.
``tests/test_notebooks.py`` executes them with nbclient.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import tempfile

import nbformat

HERE = os.path.dirname(os.path.abspath(__file__))
NOTEBOOKS = ("01_quickstart", "02_ambiguity", "03_budget")
KERNELSPEC = {"name": "python3", "display_name": "Python 3", "language": "python"}


def _cells_module(name: str):
    """The ``_cells_<name>.py`` module beside this file (loaded by path: notebooks/ is not a package)."""
    path = os.path.join(HERE, f"_cells_{name}.py")
    spec = importlib.util.spec_from_file_location(f"_focusgs_cells_{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def build_notebook(name: str) -> nbformat.NotebookNode:
    """The notebook ``name`` (one of ``NOTEBOOKS``) as an nbformat v4 node without outputs."""
    if name not in NOTEBOOKS:
        raise ValueError(f"name: expected one of {NOTEBOOKS}, got {name!r}")
    nb = nbformat.v4.new_notebook()
    nb.metadata = {"kernelspec": dict(KERNELSPEC), "language_info": {"name": "python"}}
    for index, (kind, source) in enumerate(_cells_module(name).CELLS):
        if kind == "md":
            cell = nbformat.v4.new_markdown_cell(source.strip("\n"))
        elif kind == "code":
            cell = nbformat.v4.new_code_cell(source.strip("\n"))
        else:
            raise ValueError(f"{name} cell {index}: kind expected 'md' or 'code', got {kind!r}")
        cell.id = f"{name[:2]}-{index:02d}"  # stable ids keep regenerated files byte-identical
        nb.cells.append(cell)
    nbformat.validate(nb)
    return nb


def notebook_text(name: str) -> str:
    """The exact file text written for ``name``."""
    return nbformat.writes(build_notebook(name)) + "\n"


def _write_atomic(path: str, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".ipynb", dir=os.path.dirname(path))
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only report notebooks that differ; exit 1 if any")
    parser.add_argument("--out-dir", default=HERE, help="folder to write the .ipynb files to (default: notebooks/)")
    args = parser.parse_args(argv)
    stale = []
    for name in NOTEBOOKS:
        path = os.path.join(args.out_dir, f"{name}.ipynb")
        text = notebook_text(name)
        if args.check:
            current = open(path, encoding="utf-8").read() if os.path.isfile(path) else None
            if current != text:
                stale.append(path)
        else:
            _write_atomic(path, text)
            print(f"wrote {path}")
    for path in stale:
        print(f"out of date: {path} (run python notebooks/make_notebooks.py)")
    return 1 if stale else 0


if __name__ == "__main__":
    sys.exit(main())
