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


def test_messages_are_plain_one_line_and_say_the_remedy(tmp_path, capsys):
    path = record(tmp_path / "msgs")
    lines = (path / "frames.csv").read_text().splitlines(keepends=True)
    (path / "frames.csv").write_text("".join([lines[0], lines[1], lines[1], *lines[2:]]))
    meta = path / "session.yaml"
    meta.write_text("".join(ln for ln in meta.read_text().splitlines(keepends=True)
                            if not ln.startswith("kind:")))
    (path / "results/svd").mkdir(parents=True)
    (path / "results/svd/run.yaml").write_text("method: svd\nparams: {a: [1, 2\nstatus: complete\n")
    (path / "results/svd/estimates.csv").write_text("index,success\n")
    (path / "results/calibration.yaml").write_text("format: labrig-calibration\nT: [[1, 2]\n x: :\n")
    assert main(["check", str(path)]) == 1
    out = capsys.readouterr().out
    assert "frames.csv:3: error: index 0 repeats line 2: this row is not used [index_order]" in out
    assert "np.float64" not in out
    assert "session.yaml: error: kind: missing, allowed:" in out and "got None" not in out
    [run_line] = [ln for ln in out.splitlines() if "results/svd/run.yaml" in ln]
    assert run_line.startswith("results/svd/run.yaml:3: error:")
    assert f"labrig process {path} --force --method svd" in run_line
    [cal_line] = [ln for ln in out.splitlines() if ln.startswith("results/calibration.yaml")]
    assert cal_line.startswith("results/calibration.yaml:3: error:") and "labrig calibrate" in cal_line
    assert f"labrig process {path} --calibration" in cal_line
    # one line each: PyYAML's multi-line report (with its "^" marker) is not dumped
    assert "^" not in out and "in \"<unicode string>\"" not in out
