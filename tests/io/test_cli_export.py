"""``focusgs export`` converter: PLY <-> USD through add_arguments/main."""

from __future__ import annotations

import pytest
import torch

from focusgs_warp.cli import main as cli_main
from focusgs_warp.io import ply, usd
from focusgs_warp.model.gaussians import Gaussians

pytest.importorskip("pxr")


def _run(*argv: str) -> int:
    """``focusgs export ARGV`` through the CLI's one error path (a user error returns 2)."""
    return cli_main(["export", *argv])


def _gaussians(n: int, seed: int) -> Gaussians:
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 4, generator=g)
    return Gaussians(means=torch.randn(n, 3, generator=g), quats=q / q.norm(dim=1, keepdim=True),
                     scales=torch.rand(n, 3, generator=g) + 0.01, opacities=torch.rand(n, generator=g) * 0.9 + 0.05,
                     colors=torch.rand(n, 3, generator=g))


def test_ply_to_usd_to_ply(tmp_path, capsys):
    """PLY -> USDC (with preview) -> PLY keeps every Gaussian."""
    g = _gaussians(12, 0)
    ply.export_ply(g, tmp_path / "in.ply")
    assert _run("--input", str(tmp_path / "in.ply"), "--out", str(tmp_path / "a.usdc"), "--preview-points") == 0
    assert "12 Gaussians" in capsys.readouterr().out
    assert usd.validate_stage(tmp_path / "a.usdc") == []
    assert _run("--input", str(tmp_path / "a.usdc"), "--out", str(tmp_path / "b.ply")) == 0
    back = ply.import_ply(tmp_path / "b.ply")
    torch.testing.assert_close(back.means, g.means, rtol=0, atol=1e-6)
    torch.testing.assert_close(back.opacities, g.opacities, rtol=0, atol=1e-6)


def test_usd_parts(tmp_path):
    """A USD with Base and Completion: --part picks one, no --part writes their union."""
    base, comp = _gaussians(5, 1), _gaussians(3, 2)
    src = usd.export_gaussians({"Base": base, "Completion": comp}, tmp_path / "s.usda")
    assert _run("--input", src, "--out", str(tmp_path / "all.ply")) == 0
    assert ply.import_ply(tmp_path / "all.ply").count == 8
    assert _run("--input", src, "--out", str(tmp_path / "comp.ply"), "--part", "Completion") == 0
    torch.testing.assert_close(ply.import_ply(tmp_path / "comp.ply").means, comp.means, rtol=0, atol=1e-6)
    assert _run("--input", src, "--out", str(tmp_path / "copy.usdc")) == 0
    assert sorted(usd.import_gaussians(tmp_path / "copy.usdc")) == [
        "/World/Reconstruction/Base", "/World/Reconstruction/Completion"]


def test_the_sky_goes_on_to_usd_and_is_named_when_ply_drops_it(tmp_path, capsys):
    from focusgs_warp.io.usd_sky import read_sky
    from focusgs_warp.model.sky import Sky

    sky = Sky(coeffs=torch.randn(9, 3, generator=torch.Generator().manual_seed(2)), degree=2)
    src = usd.export_gaussians({"Base": _gaussians(6, 1)}, tmp_path / "in.usdc", sky=sky)
    assert _run("--input", src, "--out", str(tmp_path / "out.usda")) == 0
    assert "6 Gaussians [Base (6)] and the sky" in capsys.readouterr().out
    copied = read_sky(usd.open_stage(str(tmp_path / "out.usda")))
    assert (tmp_path / "out_sky.png").is_file() and copied is not None
    dirs = torch.nn.functional.normalize(torch.randn(300, 3, generator=torch.Generator().manual_seed(3)), dim=-1)
    torch.testing.assert_close(copied.colour(dirs), sky.colour(dirs), atol=0.012, rtol=0)
    assert _run("--input", src, "--out", str(tmp_path / "out.ply")) == 0
    assert "is not written: PLY holds Gaussians only" in capsys.readouterr().out


def test_errors(tmp_path, capsys):
    """Unknown formats, missing files and bad parts exit with status 2 and a message."""
    src = usd.export_gaussians(_gaussians(2, 3), tmp_path / "s.usdc")
    assert _run("--input", src, "--out", str(tmp_path / "x.obj")) == 2
    assert "--out" in capsys.readouterr().err
    assert _run("--input", str(tmp_path / "none.ply"), "--out", str(tmp_path / "x.usdc")) == 2
    assert _run("--input", src, "--out", str(tmp_path / "x.ply"), "--part", "Nope") == 2
    assert "--part" in capsys.readouterr().err
