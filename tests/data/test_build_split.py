"""``focusgs data build`` into an existing split: the manifest stays the truth; failures leave the split as it was."""

from __future__ import annotations

import json
import os
import shutil

import pytest

from focusgs_warp.cli import main
from focusgs_warp.data.build import build_dataset
from focusgs_warp.data.dataset import BenchmarkDataset
from focusgs_warp.errors import DataError

SCENE = os.path.join(os.path.dirname(__file__), "..", "..", "scenes", "street_0001.usda")
SCENE2 = os.path.join(os.path.dirname(__file__), "..", "..", "scenes", "street_0002.usda")
ARGS = dict(resolution=(16, 24), samples_per_scene=1, spp=1, progress=False)


def _snapshot(folder) -> dict:
    """path -> (bytes, inode) of every file and folder under ``folder``: a rewrite with equal bytes shows too."""
    out = {}
    for base, dirs, files in os.walk(folder):
        for name in files + dirs:
            path = os.path.join(base, name)
            data = open(path, "rb").read() if name in files else None
            out[os.path.relpath(path, folder)] = (data, os.stat(path).st_ino)
    return out


@pytest.fixture(scope="module")
def one_scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("split")
    build_dataset([SCENE], root, split="train", **ARGS)
    return root


def test_second_build_merges_into_the_manifest(one_scene, tmp_path):
    """street_0001 then street_0002 into one split: the manifest lists both, the dataset reads both."""
    root = tmp_path / "d"
    shutil.copytree(one_scene, root)
    manifest = build_dataset([SCENE2], root, split="train", **ARGS)
    assert [s["key"] for s in manifest["samples"]] == ["street_0001_s000", "street_0002_s000"]
    on_disk = json.load(open(root / "train" / "manifest.json"))
    assert on_disk["samples"] == manifest["samples"]
    assert len(BenchmarkDataset(root, "train")) == 2
    assert not [n for n in os.listdir(root) if n.startswith(".tmp")]
    again = build_dataset([SCENE2], root, split="train", **ARGS)  # the same key is replaced, not duplicated
    assert len(again["samples"]) == 2


def test_other_settings_are_refused_unless_overwrite(one_scene, tmp_path):
    root = tmp_path / "d"
    shutil.copytree(one_scene, root)
    before = _snapshot(root)
    with pytest.raises(DataError, match=r"resolution \[16, 24\] \(new \[16, 28\]\).*--overwrite"):
        build_dataset([SCENE2], root, split="train", **{**ARGS, "resolution": (16, 28)})
    assert _snapshot(root) == before
    manifest = build_dataset([SCENE2], root, split="train", overwrite=True, **{**ARGS, "resolution": (16, 28)})
    assert [s["key"] for s in manifest["samples"]] == ["street_0002_s000"]
    assert sorted(os.listdir(root / "train")) == ["manifest.json", "street_0002_s000"]


def test_missing_second_scene_leaves_the_split_exactly_as_it_was(one_scene, tmp_path):
    root = tmp_path / "d"
    shutil.copytree(one_scene, root)
    before = _snapshot(root)
    with pytest.raises(FileNotFoundError, match="missing.usda"):
        build_dataset([SCENE, str(tmp_path / "missing.usda")], root, split="train", **ARGS)
    assert _snapshot(root) == before


def test_failure_during_rendering_leaves_the_split_as_it_was(one_scene, tmp_path, monkeypatch):
    """A crash while writing the 2nd sample: nothing of the failed build stays (no temp folder either)."""
    from focusgs_warp.data import build

    root = tmp_path / "d"
    shutil.copytree(one_scene, root)
    before = _snapshot(root)
    real, calls = build._write_sample, []

    def failing(folder, rendered, place):
        calls.append(place.key)
        if len(calls) == 2:
            raise OSError(28, "No space left on device")
        return real(folder, rendered, place)

    monkeypatch.setattr(build, "_write_sample", failing)
    with pytest.raises(OSError):
        build_dataset([SCENE, SCENE2], root, split="train", **ARGS)
    assert _snapshot(root) == before and sorted(os.listdir(root)) == ["train"]


def test_bad_argument_creates_no_folder(tmp_path, capsys):
    """A missing scene or a non-USD scene: exit 2, one line naming the file, no OUT/split left behind."""
    out = tmp_path / "new"
    assert main(["data", "build", "--scenes", str(tmp_path / "nope.usda"), "--out", str(out), "--split", "train",
                 "--resolution", "16x24", "--no-progress"]) == 2
    assert "nope.usda" in capsys.readouterr().err and not out.exists()
    bad = tmp_path / "bad.usda"
    bad.write_text("#usda 1.0\n(\n  defaultPrim = \"W\"\n)\ndef Xform \"W\" {\n  double3 xformOp:translate = (0, ")
    assert main(["data", "build", "--scenes", str(bad), "--out", str(out), "--split", "train", "--resolution",
                 "16x24", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "bad.usda" in err and "not a readable USD file" in err and "pxrInternal" not in err
    assert not out.exists()


def test_staging_folder_of_a_killed_build_is_removed(one_scene, tmp_path):
    root = tmp_path / "d"
    shutil.copytree(one_scene, root)
    (root / ".tmp-build-train-abc123" / "street_0002_s000").mkdir(parents=True)
    with pytest.warns(UserWarning, match=r"\.tmp-build-train-abc123 \(left by an interrupted build\)"):
        build_dataset([SCENE2], root, split="train", **ARGS)
    assert sorted(os.listdir(root)) == ["train"]
