"""``focusgs bench data`` on the CPU at a tiny size: the table's stages and the JSON it writes."""

from __future__ import annotations

import json

from focusgs_warp.cli import main


def test_bench_data_writes_json(tmp_path, capsys):
    out = tmp_path / "data.json"
    assert main(["bench", "data", "--device", "cpu", "--resolution", "28x50", "--scenes", "1", "--scene-dir",
                 str(tmp_path / "scenes"), "--spp", "1", "--warmup", "1", "--repeats", "2", "--out", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [r["stage"] for r in rows] == ["raycast", "pseudo_depth", "total"]
    assert all(r["resolution"] == "28x50" and r["repeats"] == 2 and r["median_ms"] > 0 for r in rows)
    total = rows[2]
    assert total["bins_per_s"] == 1e3 / total["median_ms"] and total["device"].startswith("CPU")
    assert "| 28x50 | total |" in capsys.readouterr().out


def test_bench_data_rejects_bad_arguments(tmp_path, capsys):
    assert main(["bench", "data", "--device", "cpu", "--resolution", "0x0", "--out", str(tmp_path / "x.json")]) == 2
    assert "resolution" in capsys.readouterr().out
    assert main(["bench", "data", "--device", "cpu", "--repeats", "0", "--out", str(tmp_path / "x.json")]) == 2
    assert "repeats" in capsys.readouterr().out
