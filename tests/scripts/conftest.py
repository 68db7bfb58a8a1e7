"""The tests of scripts/: each script loaded as a module from its file (scripts/ is not a package)."""

import importlib.util
import os

import pytest

SCRIPTS = os.path.join(os.path.dirname(__file__), "..", "..", "scripts")


@pytest.fixture
def load_script():
    """``load_script("equal_steps")``: the module of ``scripts/equal_steps.py``, freshly executed."""

    def load(name: str):
        spec = importlib.util.spec_from_file_location(f"_script_{name}", os.path.join(SCRIPTS, f"{name}.py"))
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod

    return load
