"""``focusgs bench model --floor``: each stage's operator-level floor beside the measured medians (CPU, tiny)."""

import json

import pytest

from focusgs_warp.cli import main


def test_floor_columns_are_written_per_stage(tmp_path, capsys):
    out = tmp_path / "model.json"
    argv = ["bench", "model", "--device", "cpu", "--scale", "tiny", "--resolution", "32x48", "--rows",
            "pixel_baseline,focusgs", "--repeats", "1", "--warmup", "0", "--floor", "h200", "--out", str(out)]
    assert main(argv) == 0
    rows = {r["row"]: r for r in json.loads(out.read_text())["rows"]}
    for row, stages in (("pixel_baseline", ("backbone", "pixel", "render")),
                        ("focusgs", ("backbone", "pixel", "queries", "completion", "render"))):
        r = rows[row]
        assert r["floor_card"] == "h200"
        for s in stages:
            assert r[f"{s}_floor_ms"] > 0, (row, s)
        assert "volume_floor_ms" not in r
    # same backbone, same floor; completion adds work on top of the same pixel branch
    assert rows["focusgs"]["backbone_floor_ms"] == pytest.approx(rows["pixel_baseline"]["backbone_floor_ms"])
    assert "operator-level floors [ms] on h200" in capsys.readouterr().out


def test_auto_floor_needs_a_cuda_device(tmp_path):
    with pytest.raises(SystemExit, match=r"--floor: auto needs a CUDA device, got cpu"):
        main(["bench", "model", "--device", "cpu", "--scale", "tiny", "--resolution", "32x48", "--rows",
              "pixel_baseline", "--floor", "auto", "--out", str(tmp_path / "m.json")])
