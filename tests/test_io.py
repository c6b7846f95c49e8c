"""Tests of effiscene.io: bit-exact round trips, hand-built files, corrupt files."""

from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest

from effiscene.errors import FormatError, InputError
from effiscene.io import (
    StereoCalib,
    read_calib,
    read_disp_png,
    read_flo,
    read_flow_png,
    read_image,
    read_pfm,
    read_pose_3x4,
    read_poses,
    write_calib_cam_to_cam,
    write_calib_txt,
    write_disp_png,
    write_flo,
    write_flow_png,
    write_image,
    write_pfm,
    write_pose_3x4,
    write_poses,
)

H, W = 5, 7  # H != W everywhere so a transposed index fails

# KITTI raw 2011_09_26 calib_cam_to_cam.txt (published values, abridged to the keys
# that matter plus a few others a reader must skip).
KITTI_2011_09_26 = """calib_time: 09-Jan-2012 13:57:47
corner_dist: 9.950000e-02
S_00: 1.392000e+03 5.120000e+02
K_00: 9.842439e+02 0.000000e+00 6.900000e+02 0.000000e+00 9.808141e+02 2.331966e+02 0.000000e+00 0.000000e+00 1.000000e+00
S_rect_02: 1.242000e+03 3.750000e+02
R_rect_02: 9.998817e-01 1.511453e-02 -2.841595e-03 -1.511724e-02 9.998853e-01 -9.338510e-04 2.827154e-03 9.766976e-04 9.999955e-01
P_rect_02: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03
S_rect_03: 1.242000e+03 3.750000e+02
P_rect_03: 7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 1.728540e+02 2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03
"""


def _P(fx, fy, cx, cy, tx):
    return np.array([[fx, 0, cx, -fx * tx], [0, fy, cy, 0], [0, 0, 1, 0]], dtype=np.float64)


# ---------------------------------------------------------------- flow PNG
def test_flow_png_hand_built_decodes(tmp_path):
    img = np.zeros((H, W, 3), np.uint16)  # BGR: B valid, G v, R u
    img[..., 0] = 1
    img[..., 2] = 32768 + 64 * 3 + 16  # u = 3.25
    img[..., 1] = 32768 - 64 * 2  # v = -2
    img[1, 4, 2] = 32768 + 1  # u = 1/64 at row 1, col 4
    img[2, 6, 0] = 0  # invalid at row 2, col 6
    img[2, 6, 2] = 40000
    p = tmp_path / "hand.png"
    assert cv2.imwrite(str(p), img)
    flow, valid = read_flow_png(p)
    assert flow.shape == (H, W, 2) and flow.dtype == np.float32
    assert valid.shape == (H, W) and valid.dtype == bool
    assert flow[0, 0, 0] == 3.25 and flow[0, 0, 1] == -2.0
    assert flow[1, 4, 0] == 1 / 64
    assert not valid[2, 6] and valid.sum() == H * W - 1
    assert (flow[2, 6] == 0).all()


def test_flow_png_write_channel_order(tmp_path):
    flow = np.zeros((H, W, 2), np.float32)
    flow[..., 0] = 1.5  # u
    flow[..., 1] = -0.25  # v
    write_flow_png(tmp_path / "f.png", flow)
    raw = cv2.imread(str(tmp_path / "f.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (H, W, 3)
    assert (raw[..., 0] == 1).all()
    assert (raw[..., 1] == 32768 - 16).all()
    assert (raw[..., 2] == 32768 + 96).all()


def test_flow_png_round_trip_bit_exact(tmp_path):
    rng = np.random.default_rng(0)
    codes = rng.integers(0, 65536, size=(H, W, 2))
    flow = ((codes - 32768) / 64.0).astype(np.float32)  # representable values
    valid = rng.random((H, W)) > 0.3
    write_flow_png(tmp_path / "a.png", flow, valid)
    f2, v2 = read_flow_png(tmp_path / "a.png")
    np.testing.assert_array_equal(v2, valid)
    np.testing.assert_array_equal(f2[valid], flow[valid])
    assert (f2[~valid] == 0).all()
    write_flow_png(tmp_path / "b.png", f2, v2)
    assert (tmp_path / "a.png").read_bytes() == (tmp_path / "b.png").read_bytes()


def test_flow_png_rounding_clipping_nonfinite(tmp_path):
    flow = np.zeros((H, W, 2), np.float32)
    flow[0, 0] = (0.01, -0.01)  # rounds to 1/64, -1/64
    flow[0, 1] = (1000.0, -1000.0)  # clipped
    flow[0, 2] = (np.nan, 1.0)  # non-finite -> invalid
    flow[0, 3] = (np.inf, 1.0)
    write_flow_png(tmp_path / "f.png", flow)
    f, v = read_flow_png(tmp_path / "f.png")
    assert f[0, 0, 0] == 1 / 64 and f[0, 0, 1] == -1 / 64
    assert f[0, 1, 0] == (65535 - 32768) / 64 and f[0, 1, 1] == -512.0
    assert not v[0, 2] and not v[0, 3] and v.sum() == H * W - 2


def test_flow_png_wrong_dtype_and_corrupt(tmp_path):
    p8 = tmp_path / "eight_bit.png"
    cv2.imwrite(str(p8), np.zeros((H, W, 3), np.uint8))
    with pytest.raises(FormatError, match="eight_bit.png.*uint8, 3 channels"):
        read_flow_png(p8)
    p1 = tmp_path / "one_channel.png"
    cv2.imwrite(str(p1), np.zeros((H, W), np.uint16))
    with pytest.raises(FormatError, match="one_channel.png.*1 channel"):
        read_flow_png(p1)
    good = tmp_path / "good.png"
    write_flow_png(good, np.ones((H, W, 2), np.float32))
    trunc = tmp_path / "truncated.png"
    trunc.write_bytes(good.read_bytes()[:40])
    with pytest.raises(FormatError, match="truncated.png"):
        read_flow_png(trunc)
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"this is not a png at all")
    with pytest.raises(FormatError, match="junk.png"):
        read_flow_png(junk)
    with pytest.raises(InputError, match="missing.png: no such file"):
        read_flow_png(tmp_path / "missing.png")
    with pytest.raises(ValueError, match=r"\(5, 7, 3\)"):
        write_flow_png(tmp_path / "x.png", np.zeros((H, W, 3)))


# ---------------------------------------------------------------- disparity PNG
def test_disp_png_hand_built_and_round_trip(tmp_path):
    raw = np.zeros((H, W), np.uint16)
    raw[1, 5] = 256 * 10 + 64  # 10.25 px
    raw[4, 0] = 1  # 1/256 px
    p = tmp_path / "d.png"
    cv2.imwrite(str(p), raw)
    d, v = read_disp_png(p)
    assert d.dtype == np.float32 and d.shape == (H, W)
    assert d[1, 5] == 10.25 and d[4, 0] == 1 / 256 and v.sum() == 2 and v[1, 5] and v[4, 0]
    write_disp_png(tmp_path / "e.png", d, v)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "e.png"), cv2.IMREAD_UNCHANGED), raw)
    write_disp_png(tmp_path / "f.png", *read_disp_png(tmp_path / "e.png"))
    assert (tmp_path / "e.png").read_bytes() == (tmp_path / "f.png").read_bytes()


def test_disp_png_invalid_values(tmp_path):
    d = np.full((H, W), 5.0, np.float32)
    d[0, 0] = -1.0
    d[0, 1] = np.nan
    d[0, 2] = 1e-4  # tiny but valid: stays valid (code 1)
    d[0, 3] = 1e6  # clipped
    valid = np.ones((H, W), bool)
    valid[4, 6] = False
    write_disp_png(tmp_path / "d.png", d, valid)
    d2, v2 = read_disp_png(tmp_path / "d.png")
    assert not v2[0, 0] and not v2[0, 1] and not v2[4, 6]
    assert v2[0, 2] and d2[0, 2] == 1 / 256
    assert d2[0, 3] == 65535 / 256
    assert v2.sum() == H * W - 3
    with pytest.raises(FormatError, match="d3.png.*3 channels"):
        cv2.imwrite(str(tmp_path / "d3.png"), np.zeros((H, W, 3), np.uint16))
        read_disp_png(tmp_path / "d3.png")


# ---------------------------------------------------------------- images
def test_read_image_8_and_16_bit_and_gray(tmp_path):
    bgr = np.zeros((H, W, 3), np.uint8)
    bgr[0, 1] = (10, 20, 255)  # B, G, R
    cv2.imwrite(str(tmp_path / "c.png"), bgr)
    rgb = read_image(tmp_path / "c.png")
    assert rgb.shape == (H, W, 3) and rgb.dtype == np.float32
    np.testing.assert_allclose(rgb[0, 1], [1.0, 20 / 255, 10 / 255], rtol=1e-6)
    g16 = np.zeros((H, W), np.uint16)
    g16[3, 2] = 65535
    g16[4, 6] = 32768
    cv2.imwrite(str(tmp_path / "g.png"), g16)
    g = read_image(tmp_path / "g.png")
    assert g.shape == (H, W, 3)
    assert (g[3, 2] == 1.0).all() and np.allclose(g[4, 6], 32768 / 65535)


def test_write_image_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    u8 = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    write_image(tmp_path / "a.png", u8)
    back = read_image(tmp_path / "a.png")
    np.testing.assert_array_equal(np.round(back * 255).astype(np.uint8), u8)
    write_image(tmp_path / "b.png", back)  # float path
    assert (tmp_path / "a.png").read_bytes() == (tmp_path / "b.png").read_bytes()
    write_image(tmp_path / "sub" / "dir" / "m.png", np.eye(H, W, dtype=bool))  # parents made
    m = cv2.imread(str(tmp_path / "sub" / "dir" / "m.png"), cv2.IMREAD_UNCHANGED)
    assert m.shape == (H, W) and m[2, 2] == 255 and m[2, 3] == 0
    with pytest.raises(ValueError, match=r"\(5, 7, 2\)"):
        write_image(tmp_path / "x.png", np.zeros((H, W, 2)))


def test_read_image_corrupt(tmp_path):
    p = tmp_path / "broken_image.png"
    p.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 10)
    with pytest.raises(FormatError, match="broken_image.png"):
        read_image(p)
    (tmp_path / "empty.png").write_bytes(b"")
    with pytest.raises(FormatError, match="empty.png"):
        read_image(tmp_path / "empty.png")
    with pytest.raises(InputError, match="nope.png: no such file"):
        read_image(tmp_path / "nope.png")


def test_no_temp_files_left(tmp_path):
    write_flow_png(tmp_path / "f.png", np.zeros((H, W, 2)))
    write_poses(tmp_path / "p.txt", np.eye(4)[None])
    write_flo(tmp_path / "a.flo", np.zeros((H, W, 2), np.float32))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.flo", "f.png", "p.txt"]


# ---------------------------------------------------------------- calibration
def test_kitti_cam_to_cam_baseline(tmp_path):
    p = tmp_path / "calib_cam_to_cam.txt"
    p.write_text(KITTI_2011_09_26)
    c = read_calib(p)
    fx = 7.215377e02
    expected = 3.395242e02 / fx + 4.485728e01 / fx  # P3[0,3]/-fx - P2[0,3]/-fx
    assert c.baseline == pytest.approx(expected, rel=1e-12)
    assert c.baseline == pytest.approx(0.5327, abs=1e-4)
    np.testing.assert_array_equal(c.K, [[fx, 0, 6.095593e02], [0, fx, 1.728540e02], [0, 0, 1]])
    assert c.P3[1, 3] == 2.199936e00 and c.K.dtype == np.float64


def test_calib_txt_and_writers_round_trip(tmp_path):
    fx, fy, cx, cy, b = 700.0, 690.0, 400.5, 120.25, 0.54  # fx != fy, cx != cy
    P0 = _P(fx, fy, cx, cy, 0.0)
    P1 = _P(fx, fy, cx, cy, b)
    P2 = _P(fx, fy, cx, cy, -0.06)
    P3 = _P(fx, fy, cx, cy, b - 0.06)
    write_calib_txt(tmp_path / "calib.txt", P0, P1, P2, P3, Tr=np.hstack([np.eye(3), np.ones((3, 1))]))
    c = read_calib(tmp_path / "calib.txt")
    assert c.baseline == pytest.approx(b, abs=1e-12)
    np.testing.assert_allclose(c.K, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], rtol=1e-12)
    np.testing.assert_allclose(c.P2, P2, rtol=1e-12)
    text = (tmp_path / "calib.txt").read_text()
    assert text.splitlines()[4].startswith("Tr: ")

    write_calib_cam_to_cam(tmp_path / "c2c.txt", P2, P3, image_hw=(241, 802))
    c2 = read_calib(tmp_path / "c2c.txt")
    assert c2.baseline == pytest.approx(b, abs=1e-12)
    np.testing.assert_allclose(c2.P3, P3, rtol=1e-12)
    lines = dict(l.split(":", 1) for l in (tmp_path / "c2c.txt").read_text().splitlines())
    assert [float(x) for x in lines["S_rect_02"].split()] == [802.0, 241.0]  # width height
    for key in ("K_02", "D_03", "R_rect_00", "P_rect_01", "T_03", "calib_time"):
        assert key in lines
    # T_03: camera 3 sits at +(b - 0.06) m along x from the reference camera
    assert float(lines["T_03"].split()[0]) == pytest.approx(-(b - 0.06))


@pytest.mark.parametrize(
    "text, match",
    [
        ("P0: 1 2 3\n", "P_rect_02/P_rect_03"),
        ("P2: " + " ".join(["1"] * 12) + "\n", "missing key 'P3'"),
        ("P2: " + " ".join(["1"] * 11) + "\nP3: " + " ".join(["1"] * 12) + "\n", "'P2' has 11 numbers"),
        ("P_rect_02: " + " ".join(["1"] * 11) + " abc\nP_rect_03: " + " ".join(["1"] * 12), "'P_rect_02'.*non-number"),
    ],
)
def test_calib_malformed(tmp_path, text, match):
    p = tmp_path / "bad_calib.txt"
    p.write_text(text)
    with pytest.raises(FormatError, match="bad_calib.txt: .*" + match):
        read_calib(p)


def test_calib_missing_and_binary(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_calib(tmp_path / "calib.txt")
    (tmp_path / "bin.txt").write_bytes(b"\x00\x01\x02")
    with pytest.raises(FormatError, match="bin.txt"):
        read_calib(tmp_path / "bin.txt")


def test_stereo_calib_scaled():
    fx, fy, cx, cy = 700.0, 690.0, 400.5, 120.25
    c = StereoCalib(K=_P(fx, fy, cx, cy, 0)[:, :3], baseline=0.5, P2=_P(fx, fy, cx, cy, 0), P3=_P(fx, fy, cx, cy, 0.5))
    s = c.scaled((240, 800), (120, 200))  # sy = 0.5, sx = 0.25
    sx, sy = 0.25, 0.5
    np.testing.assert_allclose(
        s.K, [[sx * fx, 0, sx * (cx + 0.5) - 0.5], [0, sy * fy, sy * (cy + 0.5) - 0.5], [0, 0, 1]], rtol=1e-12
    )
    np.testing.assert_allclose(s.P3[:, :3], s.K, rtol=1e-12)
    assert s.P3[0, 3] == pytest.approx(-s.K[0, 0] * 0.5)
    assert s.baseline == 0.5
    with pytest.raises(ValueError, match=r"\(3, 4\)"):
        StereoCalib(K=np.eye(3), baseline=1.0, P2=np.eye(3), P3=np.zeros((3, 4)))


# ---------------------------------------------------------------- poses
def test_poses_round_trip_exact(tmp_path):
    rng = np.random.default_rng(2)
    poses = np.tile(np.eye(4), (6, 1, 1))
    poses[:, :3, :] = rng.normal(size=(6, 3, 4)) * np.array([1, 1, 1, 100.0])
    poses[0, 0, 0] = 1 / 3
    write_poses(tmp_path / "p.txt", poses)
    back = read_poses(tmp_path / "p.txt")
    assert back.shape == (6, 4, 4)
    np.testing.assert_array_equal(back, poses)  # %.16e: exact float64
    lines = (tmp_path / "p.txt").read_text().splitlines()
    assert len(lines) == 6 and all(len(l.split()) == 12 for l in lines)
    assert float(lines[2].split()[3]) == poses[2, 0, 3]  # row-major: 4th number is t_x
    write_poses(tmp_path / "q.txt", back)
    assert (tmp_path / "p.txt").read_bytes() == (tmp_path / "q.txt").read_bytes()


def test_pose_3x4(tmp_path):
    T = np.eye(4)
    T[:3, 3] = (1.5, -2.0, 0.25)
    T[0, 1] = 0.1
    write_pose_3x4(tmp_path / "pose.txt", T)
    assert (tmp_path / "pose.txt").read_text().count("\n") == 1
    np.testing.assert_array_equal(read_pose_3x4(tmp_path / "pose.txt"), T)
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    with pytest.raises(FormatError, match="bad.txt.*3 numbers"):
        read_pose_3x4(tmp_path / "bad.txt")


def test_poses_malformed(tmp_path):
    p = tmp_path / "poses_bad.txt"
    p.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(FormatError, match="poses_bad.txt: line 2 has 11 numbers"):
        read_poses(p)
    p.write_text("1 0 0 0 0 1 0 0 0 0 1 x\n")
    with pytest.raises(FormatError, match="line 1 holds a non-number"):
        read_poses(p)
    p.write_text("\n")
    with pytest.raises(FormatError, match="empty"):
        read_poses(p)
    with pytest.raises(ValueError, match=r"\(2, 3\)"):
        write_poses(tmp_path / "x.txt", np.zeros((2, 3)))


# ---------------------------------------------------------------- .flo
def test_flo_hand_built_and_round_trip(tmp_path):
    flow = np.arange(H * W * 2, dtype=np.float32).reshape(H, W, 2) / 7
    flow[0, 0, 0] = np.nan
    hand = struct.pack("<fii", 202021.25, W, H) + flow.astype("<f4").tobytes()
    (tmp_path / "hand.flo").write_bytes(hand)
    back = read_flo(tmp_path / "hand.flo")
    assert back.shape == (H, W, 2)
    assert back[1, 3, 0] == flow[1, 3, 0] and back[1, 3, 1] == flow[1, 3, 1]  # u, v interleaved
    write_flo(tmp_path / "w.flo", back)
    assert (tmp_path / "w.flo").read_bytes() == hand
    assert (tmp_path / "w.flo").read_bytes()[:4] == b"PIEH"


def test_flo_corrupt(tmp_path):
    good = struct.pack("<fii", 202021.25, W, H) + np.zeros(H * W * 2, "<f4").tobytes()
    (tmp_path / "short.flo").write_bytes(good[:-4])
    with pytest.raises(FormatError, match="short.flo: truncated"):
        read_flo(tmp_path / "short.flo")
    (tmp_path / "magic.flo").write_bytes(b"XXXX" + good[4:])
    with pytest.raises(FormatError, match="magic.flo: not a .flo"):
        read_flo(tmp_path / "magic.flo")
    (tmp_path / "tiny.flo").write_bytes(b"PIE")
    with pytest.raises(FormatError, match="tiny.flo"):
        read_flo(tmp_path / "tiny.flo")


# ---------------------------------------------------------------- PFM
def test_pfm_big_endian_hand_built(tmp_path):
    data = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]], np.float32)  # rows: top, bottom
    body = data[::-1].astype(">f4").tobytes()  # stored bottom row first
    (tmp_path / "be.pfm").write_bytes(b"Pf\n3 2\n1.0\n" + body)
    back = read_pfm(tmp_path / "be.pfm")
    np.testing.assert_array_equal(back, data)
    assert back.dtype == np.float32 and back.dtype.byteorder in "=<|"
    write_pfm(tmp_path / "le.pfm", back)
    raw = (tmp_path / "le.pfm").read_bytes()
    assert raw.startswith(b"Pf\n3 2\n-1.0\n")
    assert raw.endswith(np.float32([4, 5, 6, 1, 2, 3]).astype("<f4").tobytes())


def test_pfm_round_trip_color(tmp_path):
    rng = np.random.default_rng(3)
    a = rng.normal(size=(H, W, 3)).astype(np.float32)
    write_pfm(tmp_path / "a.pfm", a)
    b = read_pfm(tmp_path / "a.pfm")
    np.testing.assert_array_equal(a, b)
    write_pfm(tmp_path / "b.pfm", b)
    assert (tmp_path / "a.pfm").read_bytes() == (tmp_path / "b.pfm").read_bytes()


def test_pfm_corrupt(tmp_path):
    (tmp_path / "trunc.pfm").write_bytes(b"PF\n4 3\n-1.0\n" + b"\x00" * 10)
    with pytest.raises(FormatError, match="trunc.pfm: truncated"):
        read_pfm(tmp_path / "trunc.pfm")
    (tmp_path / "hdr.pfm").write_bytes(b"P6\n4 3\n255\n" + b"\x00" * 36)
    with pytest.raises(FormatError, match="hdr.pfm: not a PFM"):
        read_pfm(tmp_path / "hdr.pfm")
    (tmp_path / "zero.pfm").write_bytes(b"Pf\n1 1\n0\n" + b"\x00" * 4)
    with pytest.raises(FormatError, match="zero.pfm.*scale"):
        read_pfm(tmp_path / "zero.pfm")


def test_stereo_calib_equality_and_rgba(tmp_path):
    a = StereoCalib(K=_P(700, 690, 400.5, 120.25, 0)[:, :3], baseline=0.5,
                    P2=_P(700, 690, 400.5, 120.25, 0), P3=_P(700, 690, 400.5, 120.25, 0.5))
    b = StereoCalib(K=a.K.copy(), baseline=0.5, P2=a.P2.copy(), P3=a.P3.copy())
    assert a == b and a != a.scaled((240, 800), (120, 400))
    with pytest.raises(ValueError):
        a.K[0, 0] = 1.0  # read-only arrays in a frozen dataclass
    bgra = np.zeros((H, W, 4), np.uint8)
    bgra[2, 3] = (255, 0, 0, 7)  # pure blue, almost transparent
    cv2.imwrite(str(tmp_path / "a.png"), bgra)
    np.testing.assert_array_equal(read_image(tmp_path / "a.png")[2, 3], [0, 0, 1])


def test_atomic_writes_get_umask_permissions_not_mkstemps_0600(tmp_path):
    import os
    import stat

    from effiscene.io import atomic_write_bytes

    old = os.umask(0o022)
    try:
        p = atomic_write_bytes(tmp_path / "x.bin", b"abc")
    finally:
        os.umask(old)
    assert stat.S_IMODE(os.stat(p).st_mode) == 0o644
    assert p.read_bytes() == b"abc"


def test_input_errors_survive_pickling_as_themselves():
    """A worker process's error reaches the parent as the same class and message."""
    import pickle

    from effiscene.errors import ModelError

    for err in (InputError("a.png", "not a PNG"), FormatError(None, "bad header"), ModelError("m.onnx", "old")):
        back = pickle.loads(pickle.dumps(err))
        assert type(back) is type(err) and str(back) == str(err) and (back.what, back.problem) == (err.what, err.problem)
