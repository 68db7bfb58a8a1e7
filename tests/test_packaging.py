"""Packaging: kernels/ ships as focusgs_warp.kernels (regular and editable installs), never as `kernels`; the run
configs ship with the package."""

import os
import subprocess
import sys
import venv
import zipfile

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))


def test_wheel_maps_kernels_into_the_package_and_imports_from_a_fresh_venv(tmp_path):
    """The wheel holds focusgs_warp/kernels/* and no top-level kernels; a regular install imports it."""
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", ROOT, "--no-deps", "--no-build-isolation",
                    "-w", str(wheels)], check=True, capture_output=True)
    (wheel,) = list(wheels.glob("*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    assert "focusgs_warp/kernels/raster_composite.py" in names
    assert "focusgs_warp/assets/demo.pt" in names
    assert {"focusgs_warp/configs/base.yaml", "focusgs_warp/configs/scale/paper.yaml",
            "focusgs_warp/configs/row/focusgs.yaml"} <= set(names)
    assert {n.split("/")[0] for n in names} == {"focusgs_warp", wheel.name.split("-")[0] + "-0.1.0.dist-info"}
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=True)
    py = str(env_dir / "bin" / "python")
    subprocess.run([py, "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)], check=True,
                   capture_output=True)
    probe = "import focusgs_warp.kernels as k, importlib.util as u; print(k.__file__); print(u.find_spec('kernels'))"
    out = subprocess.run([py, "-c", probe], check=True, capture_output=True, text=True, cwd=str(tmp_path)).stdout
    assert "site-packages/focusgs_warp/kernels/__init__.py" in out and out.strip().endswith("None")
    probe = "from focusgs_warp.configs import CONFIG_DIR, ROWS, SCALES; print(CONFIG_DIR, len(ROWS), len(SCALES))"
    out = subprocess.run([py, "-c", probe], check=True, capture_output=True, text=True, cwd=str(tmp_path)).stdout
    assert "site-packages/focusgs_warp/configs 11 4" in out


def test_editable_install_imports_kernels_from_the_source_tree():
    """The development (editable) install resolves focusgs_warp.kernels to the top-level kernels/ folder."""
    probe = "import focusgs_warp.kernels as k, importlib.util as u; print(k.__file__); print(u.find_spec('kernels'))"
    out = subprocess.run([sys.executable, "-c", probe], check=True, capture_output=True, text=True, cwd="/").stdout
    assert os.path.join(ROOT, "kernels", "__init__.py") in out and out.strip().endswith("None")
