"""Factory calibration files SN<serial>.conf: the vendor's format in its field variants, and broken files.

The samples follow the layout of Stereolabs' factory files (sections per eye and
resolution, [STEREO] with the baseline in mm and rotation-vector components
CV/RX/RZ per resolution); the values are made up but ZED-like.
"""

from __future__ import annotations

import numpy as np
import pytest

from drivers.camera.zed_calibration import (
    format_zed_conf,
    load_zed_conf,
    parse_zed_conf,
)
from rigcore.errors import CalibrationError
from rigcore.optics import CameraModel

# first-generation ZED: k1 k2 only, "BaseLine", no spaces
ZED_2016 = """\
[LEFT_CAM_2K]
fx=1400.26
fy=1400.26
cx=1103.51
cy=615.873
k1=-0.172982
k2=0.0264826

[LEFT_CAM_FHD]
fx=1400.26
fy=1400.26
cx=959.51
cy=556.873
k1=-0.172982
k2=0.0264826

[LEFT_CAM_HD]
fx=700.13
fy=700.13
cx=639.755
cy=370.9365
k1=-0.172982
k2=0.0264826

[LEFT_CAM_VGA]
fx=350.065
fy=350.065
cx=335.3775
cy=186.96825
k1=-0.172982
k2=0.0264826

[RIGHT_CAM_2K]
fx=1398.5
fy=1398.5
cx=1118.9
cy=601.24
k1=-0.174201
k2=0.0271148

[RIGHT_CAM_FHD]
fx=1398.5
fy=1398.5
cx=974.9
cy=542.24
k1=-0.174201
k2=0.0271148

[RIGHT_CAM_HD]
fx=699.25
fy=699.25
cx=647.45
cy=363.62
k1=-0.174201
k2=0.0271148

[RIGHT_CAM_VGA]
fx=349.625
fy=349.625
cx=339.225
cy=183.31
k1=-0.174201
k2=0.0271148

[STEREO]
BaseLine=120.062
CV_2K=0.00781358
CV_FHD=0.00781358
CV_HD=0.00781358
CV_VGA=0.00781358
RX_2K=0.00221752
RX_FHD=0.00221752
RX_HD=0.00221752
RX_VGA=0.00221752
RZ_2K=-0.000980313
RZ_FHD=-0.000980313
RZ_HD=-0.000980313
RZ_VGA=-0.000980313
"""

# ZED 2 generation: spaces around '=', p1 p2 k3, TY/TZ, extra sections
ZED2_2020 = """\
[LEFT_CAM_2K]
fx = 1064.82
fy = 1065.07
cx = 1099.05
cy = 628.813
k1 = -0.0634518
k2 = 0.0401532
p1 = -0.000375119
p2 = 0.00074809
k3 = -0.0161231

[LEFT_CAM_FHD]
fx = 1064.82
fy = 1065.07
cx = 955.05
cy = 547.813
k1 = -0.0634518
k2 = 0.0401532
p1 = -0.000375119
p2 = 0.00074809
k3 = -0.0161231

[RIGHT_CAM_FHD]
fx = 1063.51
fy = 1063.67
cx = 966.52
cy = 534.95
k1 = -0.0598217
k2 = 0.0327471
p1 = -0.000181292
p2 = 0.000279521
k3 = -0.0128633

[STEREO]
Baseline = 119.907
TY = 0.0532315
TZ = -0.270468
CV_FHD = 0.00888729
RX_FHD = 0.00108426
RZ_FHD = -0.00177049

[MISC]
Sensor_ID = 1

[IMU]
RX = 0.0
RY = 0.0
RZ = 0.0
"""

# ZED X generation: FHD1200 / SVGA sections, a LEFT_DISTO section with the 8-term model
ZEDX_2023 = """\
[LEFT_CAM_FHD1200]
fx=736.862
fy=736.696
cx=959.971
cy=600.414
k1=-0.0120856
k2=-0.0309258
p1=0.000219736
p2=5.4555e-05
k3=0.00802708

[LEFT_CAM_FHD]
fx=736.862
fy=736.696
cx=959.971
cy=540.414
k1=-0.0120856
k2=-0.0309258
p1=0.000219736
p2=5.4555e-05
k3=0.00802708

[LEFT_CAM_SVGA]
fx=368.431
fy=368.348
cx=479.7355
cy=300.057
k1=-0.0120856
k2=-0.0309258
p1=0.000219736
p2=5.4555e-05
k3=0.00802708

[LEFT_DISTO]
k1=3.15
k2=1.12
k3=0.0321
k4=3.52
k5=1.99
k6=0.187
p1=0.000219736
p2=5.4555e-05

[STEREO]
Baseline=119.8789
TY=0.0509066
TZ=0.167848
CV_FHD=0.0107261
CV_SVGA=0.0107261
CV_FHD1200=0.0107261
RX_FHD=0.00124871
RX_SVGA=0.00124871
RX_FHD1200=0.00124871
RZ_FHD=0.00138949
RZ_SVGA=0.00138949
RZ_FHD1200=0.00138949
"""

NO_DISTORTION = """\
[LEFT_CAM_FHD]
fx=1400
fy=1400
cx=960
cy=540
[STEREO]
Baseline=120
"""


def write(tmp_path, name, text, newline="\n", bom=False):
    p = tmp_path / name
    data = text.replace("\n", newline).encode()
    p.write_bytes((b"\xef\xbb\xbf" if bom else b"") + data)
    return p


def test_first_generation_file(tmp_path):
    cal = load_zed_conf(write(tmp_path, "SN1010.conf", ZED_2016))
    assert cal.serial == "1010"
    m = cal.camera_model("HD1080")
    assert (m.fx, m.fy, m.cx, m.cy, m.width, m.height) == (1400.26, 1400.26, 959.51, 556.873, 1920, 1080)
    assert (m.k1, m.k2, m.p1, m.p2, m.k3) == (-0.172982, 0.0264826, 0.0, 0.0, 0.0)
    assert cal.camera_model("HD2K").size == (2208, 1242)
    assert cal.camera_model("HD720").cx == 639.755
    assert cal.camera_model("VGA", "right").size == (672, 376)
    st = cal.stereo("HD1080")
    assert st.baseline_m == pytest.approx(0.120062)
    assert st.rotvec_rad == (0.00221752, 0.00781358, -0.000980313)
    T = st.T_right_left
    assert T[:3, 3] == pytest.approx([-0.120062, 0.0, 0.0])
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3))
    assert sorted(cal.resolutions) == ["2K", "FHD", "HD", "VGA"]


def test_second_generation_file_with_spaces_tangential_and_extra_sections(tmp_path):
    cal = load_zed_conf(write(tmp_path, "SN28000017.conf", ZED2_2020, newline="\r\n", bom=True))
    m = cal.camera_model("HD1080", "left")
    assert (m.p1, m.p2, m.k3) == (-0.000375119, 0.00074809, -0.0161231)
    assert cal.camera_model("FHD", "right").fx == 1063.51
    assert cal.baseline_m == pytest.approx(0.119907)
    st = cal.stereo("HD1080")
    assert st.translation_m == pytest.approx((-0.119907, 0.0532315e-3, -0.270468e-3))
    assert cal.section("misc")["sensor_id"] == "1"
    assert "IMU" in cal.sections  # unknown sections are kept
    with pytest.raises(CalibrationError, match=r"\[LEFT_CAM_VGA\] is missing"):
        cal.camera_model("VGA")


def test_third_generation_file_extra_resolutions_and_disto_section(tmp_path):
    cal = load_zed_conf(write(tmp_path, "SN40123456.conf", ZEDX_2023))
    assert cal.camera_model("HD1200").size == (1920, 1200)
    assert cal.camera_model("SVGA").fx == 368.431
    m = cal.camera_model("HD1080")
    assert m.k3 == 0.00802708 and m.cy == 540.414
    assert cal.section("LEFT_DISTO")["k6"] == "0.187"  # kept, not used by the 5-term model


def test_no_distortion_and_unknown_serial(tmp_path):
    cal = load_zed_conf(write(tmp_path, "factory.conf", NO_DISTORTION))
    assert cal.serial is None
    m = cal.camera_model("HD1080")
    assert not m.has_distortion
    assert m == CameraModel(1400, 1400, 960, 540, 1920, 1080)


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda t: t.replace("[LEFT_CAM_FHD]", "[LEFT_CAM_XYZ]"), r"SN1\.conf: section \[LEFT_CAM_FHD\] is missing"),
        (lambda t: t.replace("fy=1400\n", ""), r"\[LEFT_CAM_FHD\] key 'fy' is missing"),
        (lambda t: t.replace("fx=1400", "fx=1,400"), r"\[LEFT_CAM_FHD\] key 'fx' = '1,400' \(line 2\) is not a number"),
        (lambda t: t.replace("cx=960", "cx="), r"key 'cx' = '' \(line 4\) is not a number"),
        (lambda t: t.replace("cy=540", "cy=nan"), r"key 'cy' = 'nan' \(line 5\) is not finite"),
        (lambda t: t.replace("fx=1400", "fx=-1400"), r"key 'fx' = -1400.0 must be a positive"),
        (lambda t: t.replace("cy=540", "cy=540\nk1=abc"), r"key 'k1' = 'abc' \(line 6\) is not a number"),
    ],
)
def test_broken_values_name_file_section_and_key(tmp_path, edit, message):
    cal = load_zed_conf(write(tmp_path, "SN1.conf", edit(NO_DISTORTION)))
    with pytest.raises(CalibrationError, match=message):
        cal.camera_model("HD1080")


@pytest.mark.parametrize(
    "text, message",
    [
        (NO_DISTORTION.replace("fy=1400", "fy 1400"), r"line 3: 'fy 1400' is neither"),
        (NO_DISTORTION.replace("cx=960", "cx=960\nfx=1401"), r"line 5: key 'fx' appears twice in \[LEFT_CAM_FHD\] \(first on line 2\)"),
        (NO_DISTORTION.replace("[STEREO]", "[STEREO"), r"line 6: malformed section header"),
        ("\n# nothing\n", "no calibration values"),
        (NO_DISTORTION.replace("fx=1400", "=1400"), "key missing before '='"),
    ],
)
def test_broken_structure_is_rejected(tmp_path, text, message):
    p = write(tmp_path, "SN2.conf", text)
    with pytest.raises(CalibrationError, match="SN2.conf") as e:
        load_zed_conf(p)
    assert e.match(message)


def test_missing_file_and_stereo_without_baseline(tmp_path):
    with pytest.raises(CalibrationError, match="not found"):
        load_zed_conf(tmp_path / "SN3.conf")
    cal = parse_zed_conf(NO_DISTORTION.replace("Baseline=120", "TY=0"), "x.conf")
    with pytest.raises(CalibrationError, match="Baseline"):
        cal.stereo()


def test_written_files_read_back():
    left = CameraModel(1401.2, 1400.8, 961.4, 553.9, 1920, 1080, k1=-0.171, k2=0.0268, p1=1e-4)
    right = CameraModel(1399.0, 1399.3, 970.1, 548.2, 1920, 1080, k1=-0.169, k2=0.0259)
    text = format_zed_conf({"FHD": left}, {"FHD": right}, 119.95, (0.001, 0.008, -0.0005))
    cal = parse_zed_conf(text, "SN77.conf")
    for got, want in ((cal.camera_model("HD1080"), left), (cal.camera_model("HD1080", "right"), right)):
        assert np.allclose(list(got.to_dict().values()), list(want.to_dict().values()), rtol=1e-5)
    assert cal.stereo().rotvec_rad == pytest.approx((0.001, 0.008, -0.0005))
