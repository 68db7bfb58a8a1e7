"""The viser server without a browser, and the ``focusgs view`` command line (errors, URL, Ctrl-C)."""

import os
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.request

import pytest
from synthetic import synthetic_scene

from focusgs_warp import cli
from focusgs_warp.io import export_gaussians
from focusgs_warp.viewer.scene import ColorBy, Part
from focusgs_warp.viewer.server import PortInUseError, ViewerServer

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))


def visible(server):
    return {name for name, (_, handle) in server._handles.items() if handle.visible}


def test_toggles_show_and_hide_scene_nodes():
    scene = synthetic_scene()
    server = ViewerServer(scene, port=0)
    try:
        assert visible(server) >= {"/gaussians/base", "/gaussians/completion", "/segments", "/queries"}
        comp = server._handles["/gaussians/completion"][1]
        server.set_state(parts=frozenset({Part.BASE}), queries=False)
        assert "/gaussians/completion" not in visible(server) and "/queries" not in visible(server)
        assert "/gaussians/base" in visible(server) and not server._part_boxes[Part.COMPLETION].value
        server.set_state(parts=frozenset(scene.parts))
        assert server._handles["/gaussians/completion"][1] is comp  # shown again, not re-sent
        server.set_state(color_by=ColorBy.PART)
        assert server._handles["/gaussians/completion"][1] is not comp  # new colours: re-sent
        assert server._color.value == "part"
        server._part_boxes[Part.BASE].value = False  # as if clicked: the GUI callback updates the state
        assert Part.BASE not in server.state.parts and "/gaussians/base" not in visible(server)
    finally:
        server.stop()


def test_the_sky_checkbox_is_there_only_with_a_sky_and_follows_the_state(monkeypatch):
    import dataclasses

    from focusgs_warp.viewer import server as server_module

    import torch

    from focusgs_warp.model.sky import Sky

    plain = ViewerServer(synthetic_scene(), port=0)
    try:
        assert "sky" not in plain._extra_boxes
    finally:
        plain.stop()
    scene = dataclasses.replace(synthetic_scene(), sky=Sky(coeffs=torch.tensor([[1.0, -1.0, 0.5]]), degree=0))
    server = ViewerServer(scene, port=0)
    try:
        # the panel renders a copy moved to the server's device once, with the scene's colours
        moved = server._device_sky
        assert moved is not scene.sky and moved.coeffs.device == server.device
        torch.testing.assert_close(moved.colour(torch.eye(3)), scene.sky.colour(torch.eye(3)))
        skies = []
        real_render = server_module.render_frame
        monkeypatch.setattr(server_module, "render_frame", lambda *a, **k: skies.append(k["sky"]) or real_render(*a, **k))
        server._render_once((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1.0, 1.5)
        assert len(skies) == 1 and skies[0] is moved
        box = server._extra_boxes["sky"]
        assert box.value and server.state.sky
        server.set_state(sky=False)
        assert not box.value
        box.value = True  # as if clicked
        assert server.state.sky
    finally:
        server.stop()


def test_a_taken_port_is_one_clear_error():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(PortInUseError, match=f"port {port} on 127.0.0.1 is in use"):
            ViewerServer(synthetic_scene(), port=port)


def run_cli(capsys, *argv):
    rc = cli.main(["view", *map(str, argv)])
    return rc, capsys.readouterr()


def test_cli_errors_are_one_line_and_exit_code_2(tmp_path, capsys):
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.CreateNew(str(tmp_path / "mesh.usda"))
    UsdGeom.Mesh.Define(stage, "/World/Mesh")
    stage.Save()
    (tmp_path / "pts.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 0\nproperty float x\n"
                                       b"end_header\n")
    good = export_gaussians(synthetic_scene().parts[Part.BASE], tmp_path / "ok.usdc")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        taken = s.getsockname()[1]
        cases = [((tmp_path / "mesh.usda",), "mesh.usda: no Gaussian prims"),
                 ((tmp_path / "pts.ply",), "pts.ply' is not an INRIA 3DGS PLY"),
                 ((tmp_path / "nope.usdc",), "nope.usdc: no such file"),
                 ((), "give either PATH"),
                 ((good, "--checkpoint", tmp_path / "c.pt"), "give either PATH"),
                 (("--checkpoint", tmp_path / "c.pt"), "--checkpoint: no such file"),
                 ((good, "--port", taken), f"--port: port {taken} on 127.0.0.1 is in use"),
                 ((good, "--port", 70000), "--port: expected 0..65535")]
        for argv, message in cases:
            rc, out = run_cli(capsys, *argv)
            lines = out.err.strip().splitlines()
            assert rc == 2 and len(lines) == 1 and message in lines[0], (argv, out)
            assert lines[0].startswith("focusgs view: error: ") and out.out == ""


def test_cli_serves_the_page_prints_the_url_and_stops_on_ctrl_c(tmp_path):
    path = export_gaussians({"Base": synthetic_scene().parts[Part.BASE]}, tmp_path / "r.usdc")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "focusgs_warp.cli", "view", path, "--port", "0", "--device", "cpu"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    try:
        line = proc.stdout.readline()
        m = re.search(r"serving r\.usdc at (http://127\.0\.0\.1:\d+/) \(Ctrl-C to stop\)", line)
        assert m, (line, proc.stderr.read() if proc.poll() is not None else "")
        with urllib.request.urlopen(m.group(1), timeout=30) as r:
            assert r.status == 200 and b"<html" in r.read().lower()
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert "focusgs view: stopping" in out and "Traceback" not in err
