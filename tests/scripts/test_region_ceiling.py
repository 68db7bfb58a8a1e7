"""scripts/region_ceiling.py: the pooled-PSNR ceiling of fixing only the ambiguity regions."""

import json
import math

import pytest


def test_ceiling_from_pixel_errors(load_script):
    """Against errors built pixel by pixel: 10 % of pixels at MSE 0.04, the rest at 0.01."""
    mod = load_script("region_ceiling")
    err = [0.04] * 10 + [0.01] * 90
    got = mod.ceiling(0.1, -10 * math.log10(0.04), -10 * math.log10(0.01))
    assert got["pooled"] == pytest.approx(-10 * math.log10(sum(err) / 100))
    assert got["perfect_regions"] == pytest.approx(-10 * math.log10(sum(err[10:]) / 100))
    assert got["regions_at_outside_level"] == pytest.approx(20.0)
    assert got["gain_at_outside_level"] < got["gain_perfect"]


def test_bad_fraction_is_an_error(load_script):
    with pytest.raises(ValueError, match="fraction"):
        load_script("region_ceiling").ceiling(1.0, 20.0, 25.0)


def test_cli_reads_eval_json(tmp_path, capsys, load_script):
    path = tmp_path / "row_eval.json"
    path.write_text(json.dumps({"all": {"psnr": 24.0}, "regions": {"fraction": 0.1, "psnr_in": 18.0,
                                                                    "psnr_out": 24.0}}))
    out = tmp_path / "ceiling.json"
    assert load_script("region_ceiling").main([str(path), "--out", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert rows[0]["eval"] == "row_eval.json" and rows[0]["gain_perfect"] > 0
    assert "row_eval.json" in capsys.readouterr().out
    (tmp_path / "no_regions.json").write_text(json.dumps({"all": {"psnr": 24.0}, "regions": None}))
    with pytest.raises(ValueError, match="no region scores"):
        load_script("region_ceiling").main([str(tmp_path / "no_regions.json")])
