"""The real-photograph source: splits (disjoint, deterministic, reserved kept out), fetching
(fake apt-get / dpkg on PATH: error lines, idempotence, atomicity), videos."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import cv2
import numpy as np
import pytest

from effiscene.data import photos as P
from effiscene.errors import InputError

ALL_USABLE = [f"skimage/{n}" for n in P.SKIMAGE_PHOTOS] + [f"opencv/{n}" for n in P.OPENCV_PHOTOS]


def _fake_data(folder: Path, names=("aero1.jpg", "stuff.jpg", "baboon.jpg", "digits.png")) -> Path:
    """A stand-in for opencv-doc's examples/data: a few small images, a video and a non-image file."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for n in names:
        cv2.imwrite(str(folder / n), rng.integers(0, 255, (40, 60, 3), dtype=np.uint8))
    vw = cv2.VideoWriter(str(folder / "tree.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    for i in range(10):
        vw.write(np.full((48, 64, 3), 20 * i, np.uint8))
    vw.release()
    (folder / "calibration.yml").write_text("x: 1\n")
    return folder


def _script(bin_dir: Path, name: str, body: str) -> None:
    bin_dir.mkdir(exist_ok=True)
    p = bin_dir / name
    p.write_text("#!/bin/sh\n" + body)
    p.chmod(p.stat().st_mode | stat.S_IEXEC)


# ----------------------------------------------------------------------------- splits


def test_lists_are_disjoint_and_reserved_complete():
    usable = set(ALL_USABLE)
    assert len(usable) == len(ALL_USABLE)
    assert not usable & P.RESERVED
    assert not usable & set(P.EXCLUDED)
    assert not P.RESERVED & set(P.EXCLUDED)
    for must in ("aloeL.jpg", "aloeR.jpg", "building.jpg", "home.jpg", "fruits.jpg", "baboon.jpg", "leuvenA.jpg",
                 "leuvenB.jpg", "graf1.png", "graf3.png", "messi5.jpg", "smarties.png", "basketball1.png",
                 "basketball2.png", "rubberwhale1.png", "rubberwhale2.png", "starry_night.jpg", "box.png",
                 "box_in_scene.png"):
        assert f"opencv/{must}" in P.RESERVED
    assert {"skimage/motorcycle_left.png", "skimage/motorcycle_right.png"} <= P.RESERVED


def test_split_of_is_a_fixed_hash_with_both_splits_used():
    splits = {n: P.split_of(n) for n in ALL_USABLE}
    assert set(splits.values()) == {"train", "tune"}
    assert splits == {n: P.split_of(n) for n in reversed(ALL_USABLE)}
    # pinned: a change of the hash or salt would silently move photographs between train and tune
    assert [n for n, s in sorted(splits.items()) if s == "tune"] == [
        "opencv/aero1.jpg", "opencv/aero3.jpg", "opencv/board.jpg", "opencv/squirrel_cls.jpg", "opencv/stuff.jpg"]
    assert P.split_of("opencv/left.jpg") == P.split_of("opencv/right.jpg")  # one scene, one split
    for n in P.RESERVED:
        assert P.split_of(n) == "eval"
    with pytest.raises(InputError, match="logo"):
        P.split_of("opencv/opencv-logo.png")
    with pytest.raises(InputError, match="not in the list"):
        P.split_of("opencv/unknown.jpg")


def _fake_cache(tmp_path: Path) -> Path:
    """A fetched-looking cache holding every opencv-doc name of the lists (tiny images)."""
    names = P.OPENCV_PHOTOS + P.OPENCV_RESERVED + tuple(n.split("/", 1)[1] for n in P.EXCLUDED if n.startswith("opencv/"))
    return P.fetch_opencv_doc(tmp_path / "cache", source=_fake_data(tmp_path / "data", names))


def test_photos_splits_disjoint_reserved_only_in_eval(tmp_path):
    cache = _fake_cache(tmp_path)
    got = {s: P.photos(s, cache) for s in P.SPLITS}
    names = {s: {p.name for p in ph} for s, ph in got.items()}
    assert not names["train"] & names["tune"]
    assert not (names["train"] | names["tune"]) & P.RESERVED
    assert names["eval"] <= P.RESERVED and "opencv/aloeGT.png" not in names["eval"]
    assert {n for n in names["eval"] if n.startswith("opencv/")} == {f"opencv/{n}" for n in P.OPENCV_RESERVED} - {
        "opencv/aloeGT.png"}
    assert not any(n in P.EXCLUDED for s in names for n in names[s])
    for s in ("train", "tune"):
        assert names[s] == {n for n in ALL_USABLE if P.split_of(n) == s}
        assert [p.name for p in got[s]] == sorted(p.name for p in got[s])
        assert P.photo_paths(s, cache) == [p.path for p in got[s]]
        assert P.photos(s, cache) == got[s]  # deterministic
    img = got["train"][0].load()
    assert img.dtype == np.float32 and img.ndim == 3 and img.shape[2] == 3 and 0 <= img.min() <= img.max() <= 1


def test_photos_without_opencv_cache(tmp_path):
    empty = tmp_path / "none"
    train = P.photos("train", empty)
    assert all(p.source == "skimage" for p in train)
    with pytest.raises(InputError, match="photos fetch"):
        P.photos("train", empty, strict=True)
    with pytest.raises(InputError, match="split must be"):
        P.photos("test", empty)


def test_default_cache_follows_env(monkeypatch, tmp_path):
    monkeypatch.setenv("EFFISCENE_DATA", str(tmp_path))
    assert P.default_cache() == tmp_path / "photos"
    monkeypatch.delenv("EFFISCENE_DATA")
    assert P.default_cache().name == "photos"


# ----------------------------------------------------------------------------- fetching


def test_fetch_reports_apt_get_failure_in_one_line(tmp_path, monkeypatch):
    _script(tmp_path / "bin", "apt-get", 'echo "E: Unable to locate package opencv-doc" >&2\nexit 100\n')
    monkeypatch.setenv("PATH", f"{tmp_path / 'bin'}{os.pathsep}{os.environ['PATH']}")
    with pytest.raises(InputError) as ei:
        P.fetch_opencv_doc(tmp_path / "cache")
    msg = str(ei.value)
    assert msg.startswith("apt-get download opencv-doc: failed with exit code 100")
    assert "Unable to locate package opencv-doc" in msg and "\n" not in msg
    assert not (tmp_path / "cache").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["bin"]  # the temporary folder is gone


def test_fetch_reports_missing_apt_get(tmp_path, monkeypatch):
    monkeypatch.setattr(P.shutil, "which", lambda name: None)
    with pytest.raises(InputError, match="apt-get: not found"):
        P.fetch_opencv_doc(tmp_path / "cache")


def test_fetch_reports_dpkg_failure(tmp_path, monkeypatch):
    _script(tmp_path / "bin", "apt-get", "echo junk > opencv-doc_0_all.deb\n")
    _script(tmp_path / "bin", "dpkg", 'echo "dpkg-deb: error: not a Debian format archive" >&2\nexit 2\n')
    monkeypatch.setenv("PATH", f"{tmp_path / 'bin'}{os.pathsep}{os.environ['PATH']}")
    with pytest.raises(InputError, match=r"^dpkg -x .*failed with exit code 2: dpkg-deb: error: not a Debian"):
        P.fetch_opencv_doc(tmp_path / "cache")
    assert not (tmp_path / "cache").exists()


def test_fetch_with_fake_tools_is_idempotent_and_keeps_only_media(tmp_path, monkeypatch):
    pkg = tmp_path / "pkg"
    _fake_data(pkg / "usr/share/doc/opencv-doc/examples/data")
    calls = tmp_path / "calls"
    # apt-get "downloads" a tarball standing in for the .deb; dpkg -x unpacks it
    _script(tmp_path / "bin", "apt-get", f'echo apt >> {calls}\ntar -C {pkg} -cf opencv-doc_1_all.deb usr\n')
    _script(tmp_path / "bin", "dpkg", 'mkdir -p "$3" && tar -C "$3" -xf "$2"\n')
    monkeypatch.setenv("PATH", f"{tmp_path / 'bin'}{os.pathsep}{os.environ['PATH']}")
    cache = tmp_path / "c" / "photos"
    assert P.fetch_opencv_doc(cache) == cache
    assert P.is_fetched(cache)
    assert sorted(p.name for p in cache.iterdir()) == sorted(
        ["MANIFEST.json", "aero1.jpg", "stuff.jpg", "baboon.jpg", "digits.png", "tree.avi"])
    assert P.fetch_opencv_doc(cache) == cache  # complete: nothing is run
    assert calls.read_text().count("apt") == 1
    (cache / "stuff.jpg").unlink()  # incomplete: fetched again
    assert not P.is_fetched(cache)
    P.fetch_opencv_doc(cache)
    assert P.is_fetched(cache) and calls.read_text().count("apt") == 2
    assert sorted(p.name for p in cache.parent.iterdir()) == ["photos"]


def test_fetch_from_non_opencv_folder_is_a_format_error(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no opencv-doc examples data"):
        P.fetch_opencv_doc(tmp_path / "cache", source=tmp_path / "empty")


# ----------------------------------------------------------------------------- videos


def test_video_frames_split_and_step(tmp_path):
    cache = P.fetch_opencv_doc(tmp_path / "cache", source=_fake_data(tmp_path / "data"))
    assert P.video_frame_count("tree.avi", cache) == 10
    assert P.video_split_range("tree.avi", "train", cache) == range(8)
    assert P.video_split_range("tree.avi", "tune", cache) == range(8, 10)
    frames = list(P.video_frames("tree.avi", cache))
    assert len(frames) == 10 and frames[0].shape == (48, 64, 3) and frames[0].dtype == np.float32
    means = [float(f.mean()) for f in P.video_frames("tree.avi", cache, split="tune")]
    assert np.allclose(means, [20 * 8 / 255, 20 * 9 / 255], atol=0.02)
    assert len(list(P.video_frames("tree.avi", cache, step=3, max_frames=2, split="train"))) == 2
    with pytest.raises(InputError, match="unknown video"):
        P.video_path("Megamind.avi", cache)
    with pytest.raises(InputError, match="photos fetch"):
        P.video_path("vtest.avi", tmp_path / "none")


# ----------------------------------------------------------------------------- the real package


@pytest.mark.skipif(not P.is_fetched(), reason="opencv-doc not fetched (run `effiscene photos fetch`)")
def test_every_cached_opencv_image_is_classified():
    files = P.cached_files()
    imgs = {f"opencv/{n}" for n in files if not n.endswith(".avi")}
    known = {f"opencv/{n}" for n in P.OPENCV_PHOTOS + P.OPENCV_RESERVED} | set(P.EXCLUDED)
    assert imgs <= known, sorted(imgs - known)
    assert set(P.VIDEOS) <= set(files)


@pytest.mark.skipif(not (P.is_fetched() or os.environ.get("EFFISCENE_TEST_FETCH")),
                    reason="opencv-doc not fetched; EFFISCENE_TEST_FETCH=1 downloads it")
def test_real_fetch_of_the_default_cache():
    cache = P.fetch_opencv_doc()  # a no-op when already fetched
    assert P.is_fetched(cache) and (cache / "vtest.avi").is_file()
    assert len(P.photos("eval", cache)) == 2 + len(P.OPENCV_RESERVED) - 1


# ----------------------------------------------------------------------------- the command line


def test_cli_fetch_error_is_one_line_exit_2_and_list(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from effiscene.cli.main import app

    _script(tmp_path / "bin", "apt-get", 'echo "E: Unable to locate package opencv-doc" >&2\nexit 100\n')
    monkeypatch.setenv("PATH", f"{tmp_path / 'bin'}{os.pathsep}{os.environ['PATH']}")
    res = CliRunner().invoke(app, ["photos", "fetch", "--cache", str(tmp_path / "c")])
    assert res.exit_code == 2
    assert "failed with exit code 100: E: Unable to locate package opencv-doc" in res.output
    cache = P.fetch_opencv_doc(tmp_path / "c", source=_fake_data(tmp_path / "data"))
    res = CliRunner().invoke(app, ["photos", "fetch", "--cache", str(cache)])
    assert res.exit_code == 0 and "already installed" in res.output
    res = CliRunner().invoke(app, ["photos", "list", "--split", "tune", "--cache", str(cache),
                                   "--json", str(tmp_path / "l.json")])
    assert res.exit_code == 0, res.output
    assert "opencv/aero1.jpg" in res.output and "opencv/baboon.jpg" not in res.output
    assert "tree.avi: train frames 0-7, tune frames 8-9" in res.output


def test_street_textures_are_never_tuned_on():
    """The street family's textures were trained on: none of them may be in the tune split."""
    from effiscene.synth.textures import TEXTURE_FILES

    used = {f"skimage/{f}" for f in TEXTURE_FILES if f in P.SKIMAGE_PHOTOS}
    assert used <= P.STREET_TEXTURES
    assert all(P.split_of(n) == "train" for n in used)
