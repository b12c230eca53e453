"""``labrig check SESSION``: the report with file:line, exit 0 when valid, 1 when not."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from labrig.cli import main
from rigcore.optics import CameraModel
from sessions import SessionWriter

CAM = CameraModel(fx=20.0, fy=20.0, cx=7.5, cy=5.5, width=16, height=12)


def record(path, n=3, close="complete"):
    w = SessionWriter.create(path, {"kind": "sweep", "camera": CAM})
    for k in range(n):
        rel = w.write_image(k, np.full((12, 16), k, np.uint8))
        w.append_frame({"index": k, "nominal_angle_deg": 0.84 * k, "trigger_host_time_s": float(k),
                        "exposure_host_time_s": k + 0.01, "image": rel})
    w.close(close, "operator stop" if close == "interrupted" else "")
    return path


def test_valid_session_exits_0(tmp_path, capsys):
    path = record(tmp_path / "ok")
    assert main(["check", str(path)]) == 0
    out = capsys.readouterr().out
    assert f"{path}: valid (complete, 3 frame(s), 3 image(s)): 0 error(s), 0 warning(s)" in out


def test_interrupted_session_is_valid_with_warnings(tmp_path, capsys):
    path = record(tmp_path / "int", close="interrupted")
    assert main(["check", str(path)]) == 0
    out = capsys.readouterr().out
    assert "session.yaml:" in out and "interrupted: operator stop" in out
    assert main(["check", "--errors-only", str(path)]) == 0
    assert "warning:" not in capsys.readouterr().out


def test_invalid_session_exits_1_and_lists_file_line(tmp_path, capsys):
    path = record(tmp_path / "bad")
    (path / "images" / "frame_000001.png").unlink()
    lines = (path / "frames.csv").read_text().splitlines()
    lines[3] = "2,oops"
    (path / "frames.csv").write_text("\n".join(lines) + "\n")
    assert main(["check", str(path)]) == 1
    out = capsys.readouterr().out
    assert "frames.csv:3: error: image 'images/frame_000001.png' does not exist" in out
    assert "frames.csv:4: error:" in out and "[malformed_row]" in out
    assert "INVALID" in out.splitlines()[-1]


def test_not_a_session_exits_1(tmp_path, capsys):
    assert main(["check", str(tmp_path)]) == 1
    assert "not a labrig session" in capsys.readouterr().out


def test_no_decode_skips_image_decoding(tmp_path):
    path = record(tmp_path / "corrupt")
    (path / "images" / "frame_000002.png").write_bytes(b"broken")
    assert main(["check", str(path)]) == 1
    assert main(["check", "--no-decode", str(path)]) == 0


def test_console_script_exit_status(tmp_path):
    path = record(tmp_path / "bad", n=2)
    (path / "images" / "frame_000000.png").unlink()
    r = subprocess.run([sys.executable, "-m", "labrig", "check", str(path)], capture_output=True, text=True)
    assert r.returncode == 1 and "missing_image" in r.stdout
