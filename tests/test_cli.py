"""End-to-end tests of the focusgs command: data build -> train -> resume -> eval -> render -> export."""

import json
import os
import subprocess
import sys

from focusgs_warp.cli import main

ROOT = os.path.join(os.path.dirname(__file__), "..")
SCENE = os.path.join(ROOT, "scenes", "street_0001.usda")


def test_build_train_resume_eval_render_export(tmp_path):
    """A 2-step run trains, resumes to step 3, evaluates (JSON + markdown), renders PNG/GIF and exports USD."""
    data = str(tmp_path / "data")
    for split in ("train", "test"):
        assert main(["data", "build", "--scenes", SCENE, "--out", data, "--split", split, "--resolution", "40x72",
                     "--samples-per-scene", "1", "--no-progress", "--spp", "1"]) == 0
    out = str(tmp_path / "run")
    common = ["--row", "focusgs", "--scale", "tiny", "--device", "cpu", f"data.root={data}", f"trainer.out_dir={out}",
              "trainer.warmup_steps=1", "trainer.progress_bar=false", "model.completion.n_queries=100",
              "model.completion.n_blocks=1", "trainer.tensorboard=false", "trainer.preview_every=0"]
    assert main(["train", *common, "trainer.max_steps=2"]) == 0
    assert main(["train", *common, "trainer.max_steps=3", "--resume"]) == 0
    ckpts = sorted(os.listdir(os.path.join(out, "checkpoints")))
    assert ckpts[-1] == "step_00000003.pt"
    ckpt = os.path.join(out, "checkpoints", ckpts[-1])
    assert main(["eval", "--checkpoint", ckpt, "--warmup", "0"]) == 0
    result = json.load(open(os.path.join(out, "checkpoints", "eval.json")))
    assert result["samples"] == 1 and result["counts"]["completion"] == 100
    assert result["precision"] == "fp32"  # the default "auto" on CPU
    assert result["novel"]["psnr"] is not None and result["all"]["pcc"] is not None
    assert result["all"]["lpips"] is None and "unavailable" in result["lpips_note"]
    assert result["input"]["psnr"] is not None and result["regions"]["psnr_out"] is not None
    assert main(["eval", "--checkpoint", ckpt, "--warmup", "0", "--data", data, "--data-kind", "synthetic",
                 "--split", "train", "--precision", "bf16", "--out", str(tmp_path / "train_eval.json")]) == 0
    train_eval = json.load(open(tmp_path / "train_eval.json"))
    assert train_eval["samples"] == 1 and train_eval["precision"] == "bf16"
    assert main(["render", "--checkpoint", ckpt, "--out", str(tmp_path / "render")]) == 0
    pngs = [f for f in os.listdir(tmp_path / "render") if f.endswith(".png")]
    assert len(pngs) == 12 and os.path.isfile(tmp_path / "render" / "views.gif")


def test_bench_raster_writes_json(tmp_path, capsys):
    """focusgs bench raster runs a scaled-down case on CPU and writes its JSON table: one row per tile test,
    each with its forward stage times; the box test makes more intersections on the same scene."""
    out = str(tmp_path / "raster.json")
    assert main(["bench", "raster", "--device", "cpu", "--cases", "a", "--cpu-scale", "4000", "--repeats", "1",
                 "--tile-test", "ellipse,box", "--cpu-threads", "1,2", "--out", out]) == 0
    result = json.load(open(out))
    rows = result["rows"]
    assert result["tile_tests"] == ["ellipse", "box"]
    assert [(r["tile_test"], r["cpu_threads"]) for r in rows] == [("ellipse", 1), ("ellipse", 2), ("box", 1),
                                                                  ("box", 2)]
    assert rows[0]["intersections"] == rows[1]["intersections"]  # same scene at either thread count
    rows = rows[::2]
    assert all(r["case"] == "a" and r["fwd_ms"] > 0 and r["scaled_down_by"] == 4000 for r in rows)
    assert all(r[f"{s}_ms"] > 0 for r in rows for s in ("project", "bin", "composite"))
    assert rows[1]["intersections"] > rows[0]["intersections"] > 0  # the tile test reaches rasterize
    header = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("| case |"))
    assert header.startswith("| case | tile_test | cpu_threads |") and "| project_ms | bin_ms | composite_ms | fwd_ms |" in header


def test_demo_reconstructs_with_the_shipped_checkpoint(tmp_path):
    """focusgs demo writes 12 novel views, a GIF, a valid USD stage and a PLY with the shipped checkpoint."""
    from focusgs_warp.io import import_gaussians, import_ply, validate_stage

    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--device", "cpu"]) == 0
    assert len(list((out / "novel").glob("*.png"))) == 12 and (out / "novel" / "views.gif").is_file()
    assert validate_stage(str(out / "reconstruction.usdc")) == []
    parts = import_gaussians(str(out / "reconstruction.usdc"))
    assert sorted(p.rsplit("/", 1)[-1] for p in parts) == ["Base", "Completion"]
    assert import_ply(str(out / "reconstruction.ply")).count == sum(g.count for g in parts.values())


def test_demo_exports_the_sky_of_a_model_with_one(tmp_path, tiny_dataset):
    """A checkpoint with ``model.sky`` gives the demo's USD stage a DomeLight and its lat-long PNG, baked from
    the sky the demo's renders show (the zenith texel against the sky head's colour straight up)."""
    import cv2
    import torch

    from focusgs_warp.demo import build_sample
    from focusgs_warp.io import validate_stage
    from focusgs_warp.restore import model_from_checkpoint
    from pxr import Usd, UsdLux
    from tiny_model import tiny_train_args

    run = tmp_path / "run"
    assert main(tiny_train_args(tiny_dataset, str(run), "trainer.max_steps=1", "model.sky={}")) == 0
    ckpt = str(run / "checkpoints" / "step_00000001.pt")
    out = tmp_path / "demo"
    assert main(["demo", "--checkpoint", ckpt, "--out", str(out), "--device", "cpu"]) == 0
    usd_path = out / "reconstruction.usdc"
    assert validate_stage(str(usd_path)) == []
    stage = Usd.Stage.Open(str(usd_path))
    light = UsdLux.DomeLight(stage.GetPrimAtPath("/World/Sky"))
    assert light and light.GetTextureFileAttr().Get().resolvedPath == str(out / "reconstruction_sky.png")
    texture = cv2.imread(str(out / "reconstruction_sky.png"))[..., ::-1]
    model, _, _ = model_from_checkpoint(ckpt)
    _, sample = build_sample(str(tmp_path / "again"), 101, (24, 40), "cpu")
    with torch.no_grad():
        zenith = model.eval()(sample).sky.colour(torch.tensor([0.0, 0.0, 1.0]))
    assert (abs(texture[0].astype(float) / 255 - zenith.numpy()) <= 1 / 255).all()


def test_the_parser_imports_only_the_command_on_the_line():
    """``focusgs --help`` imports no command module (nor torch); ``focusgs eval ...`` imports eval's only."""
    code = ("import sys; from focusgs_warp.cli import build_parser; build_parser(sys.argv[1:]); "
            "print(' '.join(sorted(m for m in sys.modules if m.startswith('focusgs_warp.') or m == 'torch')))")
    bare = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert bare == ["focusgs_warp.cli", "focusgs_warp.errors"]
    evaluated = subprocess.run([sys.executable, "-c", code, "eval"], capture_output=True, text=True,
                               check=True).stdout.split()
    assert "focusgs_warp.eval.cli_eval" in evaluated and "focusgs_warp.train.cli_train" not in evaluated
