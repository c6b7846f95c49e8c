"""Real photographs and videos: the one source of real images for training, tuning and checks.

Two sources, both installed from the project's own files (no hand copying):

- **scikit-image** sample images, read straight from the installed package's
  ``skimage/data/`` folder (files only: nothing is downloaded, and scikit-image
  itself is never imported).
- **Debian's opencv-doc** package: ``effiscene photos fetch`` (or
  :func:`fetch_opencv_doc`) runs ``apt-get download opencv-doc``, unpacks it with
  ``dpkg -x`` and keeps the image and video files of
  ``usr/share/doc/opencv-doc/examples/data/`` (about 20 MB) in the cache folder.

**Cache folder** (:func:`default_cache`): ``$EFFISCENE_DATA/photos`` when
``EFFISCENE_DATA`` is set, else ``data/photos/`` in the repository checkout the
package runs from (git-ignored), else ``~/.cache/effiscene/photos``.

**Splits** (:func:`photos`, :func:`photo_paths`):

- ``"eval"``: the :data:`RESERVED` photographs, for evaluation only. Never
  train, tune or pick checkpoints on them.
- ``"train"`` / ``"tune"``: the other natural photographs
  (:data:`SKIMAGE_PHOTOS`, :data:`OPENCV_PHOTOS`), split by a hash of the name
  (:func:`split_of`), so the split of a photograph never depends on which
  other files exist, on their order or on a random state. Photographs of one
  scene (a stereo pair, two shots of one object) share a group key and so
  always share a split. The scikit-image photographs the street scenes are
  textured with (:data:`STREET_TEXTURES`) are always ``"train"``: the shipped
  networks have seen them. Any other group goes to ``"tune"`` with probability
  :data:`TUNE_PERCENT` % (today 5 of the 29 photographs, all opencv-doc's:
  aero1/aero3, board, squirrel_cls and stuff); the rest is ``"train"``.

Non-photographs (logos, chessboards and calibration boards, text, digits,
drawings, renders, gradients, masks) are listed in :data:`EXCLUDED` with the
reason; a file that is in none of the lists (e.g. from another opencv-doc
version) is never used.

**Videos** (:func:`video_frames`): ``vtest.avi`` and ``tree.avi`` of opencv-doc,
for the monocular flow losses. The first :data:`VIDEO_TRAIN_FRACTION` (80 %)
of each video's frames are ``"train"``, the rest ``"tune"``; a consecutive
pair of one split never straddles the boundary.

Images are returned as ``(H, W, 3)`` float32 RGB in [0, 1] (gray files are
repeated to 3 channels, alpha is dropped). numpy + OpenCV, no torch.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from effiscene.errors import FormatError, InputError

__all__ = [
    "Photo",
    "SPLITS",
    "RESERVED",
    "SKIMAGE_RESERVED",
    "OPENCV_RESERVED",
    "SKIMAGE_PHOTOS",
    "OPENCV_PHOTOS",
    "EXCLUDED",
    "VIDEOS",
    "VIDEO_TRAIN_FRACTION",
    "TUNE_PERCENT",
    "STREET_TEXTURES",
    "default_cache",
    "skimage_dir",
    "is_fetched",
    "cached_files",
    "fetch_opencv_doc",
    "split_of",
    "photos",
    "photo_paths",
    "load_image",
    "video_path",
    "video_frame_count",
    "video_split_range",
    "video_frames",
]

SPLITS = ("train", "tune", "eval")

#: Reserved scikit-image files (the Middlebury motorcycle stereo pair and its disparity).
SKIMAGE_RESERVED: tuple[str, ...] = ("motorcycle_left.png", "motorcycle_right.png")

#: Reserved opencv-doc files. ``aloeGT.png`` is a disparity map, not a photograph:
#: reserved, but not returned by ``photos("eval")``.
OPENCV_RESERVED: tuple[str, ...] = (
    "aloeL.jpg", "aloeR.jpg", "aloeGT.png",
    "building.jpg", "home.jpg", "fruits.jpg", "baboon.jpg",
    "leuvenA.jpg", "leuvenB.jpg", "graf1.png", "graf3.png",
    "messi5.jpg", "smarties.png", "basketball1.png", "basketball2.png",
    "rubberwhale1.png", "rubberwhale2.png", "starry_night.jpg",
    "box.png", "box_in_scene.png",
)

#: Every reserved file, as ``source/name`` (evaluation only).
RESERVED: frozenset[str] = frozenset(
    [f"skimage/{n}" for n in SKIMAGE_RESERVED] + [f"opencv/{n}" for n in OPENCV_RESERVED]
)

#: Natural photographs of scikit-image that may be trained / tuned on.
SKIMAGE_PHOTOS: tuple[str, ...] = (
    "astronaut.png", "brick.png", "camera.png", "cell.png", "chelsea.png", "clock_motion.png",
    "coffee.png", "coins.png", "grass.png", "gravel.png", "hubble_deep_field.jpg", "ihc.png",
    "moon.png", "retina.jpg", "rocket.jpg",
)

#: Natural photographs of opencv-doc that may be trained / tuned on.
OPENCV_PHOTOS: tuple[str, ...] = (
    "aero1.jpg", "aero3.jpg", "apple.jpg", "blox.jpg", "board.jpg", "butterfly.jpg",
    "chicky_512.png", "ela_original.jpg", "left.jpg", "right.jpg", "licenseplate_motion.jpg",
    "orange.jpg", "squirrel_cls.jpg", "stuff.jpg",
)

#: Files that are never used as photographs, with the reason.
EXCLUDED: dict[str, str] = {
    **{f"skimage/{n}": "chessboard" for n in ("chessboard_GRAY.png", "chessboard_RGB.png")},
    "skimage/color.png": "synthetic colour wheel",
    "skimage/horse.png": "silhouette",
    "skimage/logo.png": "logo",
    "skimage/microaneurysms.png": "102x102 crop, too small",
    "skimage/page.png": "text",
    "skimage/phantom.png": "synthetic phantom",
    "skimage/text.png": "text",
    **{f"opencv/{n}": "render" for n in ("Blender_Suzanne1.jpg", "Blender_Suzanne2.jpg")},
    "opencv/HappyFish.jpg": "drawing",
    "opencv/LinuxLogo.jpg": "logo",
    "opencv/WindowsLogo.jpg": "logo",
    "opencv/opencv-logo.png": "logo",
    "opencv/opencv-logo-white.png": "logo",
    "opencv/cards.png": "synthetic drawing",
    "opencv/chessboard.png": "chessboard",
    "opencv/detect_blob.png": "synthetic shapes",
    "opencv/digits.png": "digits",
    "opencv/ela_modified.jpg": "edited copy of ela_original.jpg",
    "opencv/ellipses.jpg": "synthetic shapes",
    "opencv/gradient.png": "synthetic gradient",
    "opencv/imageTextN.png": "text",
    "opencv/imageTextR.png": "text",
    **{f"opencv/{s}{i:02d}.jpg": "calibration chessboard"
       for s in ("left", "right") for i in (1, 2, 3, 4, 5, 6, 7, 8, 9, 11, 12, 13, 14)},
    "opencv/mask.png": "mask",
    "opencv/ml.png": "drawing",
    "opencv/notes.png": "sheet music",
    "opencv/pca_test1.jpg": "black shapes on paper",
    **{f"opencv/pic{i}.png": "synthetic shapes" for i in range(1, 7)},
    "opencv/sudoku.png": "printed digits",
    "opencv/templ.png": "mask",
    "opencv/tmpl.png": "mask",
    "opencv/text_defocus.jpg": "text",
    "opencv/text_motion.jpg": "text",
}

#: Photographs of one scene: they share a group key, hence a split.
_GROUPS: dict[str, str] = {
    "opencv/left.jpg": "opencv/left_right", "opencv/right.jpg": "opencv/left_right",
    "opencv/aero1.jpg": "opencv/aero", "opencv/aero3.jpg": "opencv/aero",
}

#: The videos of opencv-doc used for training (frames 0 … 80 %) and tuning (the rest).
VIDEOS: tuple[str, ...] = ("vtest.avi", "tree.avi")
VIDEO_TRAIN_FRACTION = 0.8

#: scikit-image photographs the street scene family textures its scenes with
#: (``effiscene.synth.textures.TEXTURE_FILES``): every shipped network was trained on
#: them, so they are always "train" — a tuning split holding them would not be held aside.
STREET_TEXTURES = frozenset({
    "skimage/astronaut.png", "skimage/brick.png", "skimage/camera.png", "skimage/cell.png",
    "skimage/chelsea.png", "skimage/coffee.png", "skimage/coins.png", "skimage/grass.png",
    "skimage/gravel.png", "skimage/hubble_deep_field.jpg", "skimage/ihc.png", "skimage/moon.png",
    "skimage/retina.jpg", "skimage/rocket.jpg",
})

#: Percent of the other photographs' groups that go to "tune" (by hash).
TUNE_PERCENT = 40
_SALT = "effiscene-photos-v1"

_IMAGE_EXT = (".jpg", ".jpeg", ".png")
_VIDEO_EXT = (".avi",)
_MANIFEST = "MANIFEST.json"
_DOC_DATA = Path("usr/share/doc/opencv-doc/examples/data")


@dataclass(frozen=True)
class Photo:
    """One photograph: ``name`` is ``"skimage/<file>"`` or ``"opencv/<file>"``, ``path`` the file."""

    name: str
    path: Path

    @property
    def source(self) -> str:
        """``"skimage"`` or ``"opencv"``."""
        return self.name.split("/", 1)[0]

    def load(self) -> np.ndarray:
        """The photograph as ``(H, W, 3)`` float32 RGB in [0, 1]."""
        return load_image(self.path)


# ----------------------------------------------------------------------------- locations


def default_cache() -> Path:
    """The opencv-doc cache folder (module docstring: ``$EFFISCENE_DATA/photos``, the
    checkout's ``data/photos/``, else ``~/.cache/effiscene/photos``)."""
    env = os.environ.get("EFFISCENE_DATA")
    if env:
        return Path(env).expanduser() / "photos"
    root = Path(__file__).resolve().parents[2]
    if (root / "pyproject.toml").is_file() and (root / "effiscene").is_dir():
        return root / "data" / "photos"
    return Path.home() / ".cache" / "effiscene" / "photos"


def skimage_dir() -> Path | None:
    """``skimage/data/`` of the installed scikit-image, or None when it is not installed."""
    spec = importlib.util.find_spec("skimage")
    if spec is None or not spec.submodule_search_locations:
        return None
    d = Path(list(spec.submodule_search_locations)[0]) / "data"
    return d if d.is_dir() else None


def _cache(cache: Path | str | None) -> Path:
    return default_cache() if cache is None else Path(cache)


def _read_manifest(cache: Path) -> dict[str, int] | None:
    try:
        files = json.loads((cache / _MANIFEST).read_text())["files"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return files if isinstance(files, dict) else None


def is_fetched(cache: Path | str | None = None) -> bool:
    """True when the cache holds a complete fetch: its manifest and every file it lists, of its size."""
    cache = _cache(cache)
    files = _read_manifest(cache)
    if not files:
        return False
    for name, size in files.items():
        p = cache / name
        if not p.is_file() or p.stat().st_size != size:
            return False
    return True


def cached_files(cache: Path | str | None = None) -> dict[str, int]:
    """``{file name: size}`` of a fetched cache (empty when there is none)."""
    return dict(_read_manifest(_cache(cache)) or {})


# ----------------------------------------------------------------------------- fetching


def _run(cmd: list[str], cwd: Path, what: str) -> None:
    """Run ``cmd`` in ``cwd``; a missing program or a non-zero exit is one InputError line."""
    exe = shutil.which(cmd[0])
    if exe is None:
        raise InputError(cmd[0], f"not found: {what} needs Debian/Ubuntu's {cmd[0]} "
                         "(or pass an unpacked opencv-doc folder or .deb as the source)")
    try:
        res = subprocess.run([exe, *cmd[1:]], cwd=cwd, capture_output=True, text=True, timeout=1800)
    except subprocess.TimeoutExpired:
        raise InputError(" ".join(cmd), "timed out after 30 min") from None
    if res.returncode != 0:
        lines = [ln.strip() for ln in (res.stderr or res.stdout or "").splitlines() if ln.strip()]
        last = lines[-1] if lines else "no output"
        raise InputError(" ".join(cmd), f"failed with exit code {res.returncode}: {last}")


def _unpack(source: Path | None, work: Path) -> Path:
    """The ``examples/data`` folder of opencv-doc: downloaded, from a .deb, or an unpacked tree."""
    if source is not None and source.is_dir():
        for cand in (source / _DOC_DATA, source):
            if cand.is_dir() and any(cand.glob("*.avi")):
                return cand
        raise FormatError(source, f"has no opencv-doc examples data (looked for {_DOC_DATA})")
    if source is None:
        _run(["apt-get", "download", "opencv-doc"], work, "fetching opencv-doc")
        debs = sorted(work.glob("opencv-doc_*.deb"))
        if not debs:
            raise FormatError(work, "apt-get download opencv-doc left no opencv-doc_*.deb")
        deb = debs[-1]
    else:
        if not source.is_file():
            raise InputError(source, "no such file or folder")
        deb = source
    out = work / "x"
    _run(["dpkg", "-x", str(deb.resolve()), str(out)], work, "unpacking opencv-doc")
    data = out / _DOC_DATA
    if not data.is_dir():
        raise FormatError(deb, f"is not opencv-doc: it has no {_DOC_DATA}")
    return data


def fetch_opencv_doc(cache: Path | str | None = None, source: Path | str | None = None,
                     force: bool = False) -> Path:
    """Install opencv-doc's example images and videos into ``cache`` and return ``cache``.

    Idempotent: a complete cache (:func:`is_fetched`) is left as it is unless
    ``force``. Atomic: everything is written to a temporary sibling folder that
    replaces ``cache`` only once complete, so an interrupted or failed fetch
    leaves the previous state. Only the top-level image (jpg/png) and video
    (avi) files of ``examples/data/`` are kept (every photo, reserved or not,
    so that the cache is the same for every split).

    Args:
        cache: target folder (default :func:`default_cache`).
        source: None to ``apt-get download opencv-doc``; else a local
            ``opencv-doc_*.deb`` or an unpacked package / ``examples/data`` folder.
        force: fetch again even when the cache is complete.

    Raises:
        InputError: apt-get or dpkg is missing or fails (one line, with the tool's last message).
        FormatError: the package has no ``examples/data`` folder or no files to keep.
    """
    cache = _cache(cache)
    if not force and is_fetched(cache):
        return cache
    if cache.exists() and not cache.is_dir():
        raise InputError(cache, "exists and is not a directory")
    cache.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{cache.name}-fetch-", dir=cache.parent))
    try:
        data = _unpack(None if source is None else Path(source), work)
        stage = work / "photos"
        stage.mkdir()
        files: dict[str, int] = {}
        for p in sorted(data.iterdir()):
            if p.is_file() and p.suffix.lower() in _IMAGE_EXT + _VIDEO_EXT:
                shutil.copyfile(p, stage / p.name)
                files[p.name] = (stage / p.name).stat().st_size
        if not files:
            raise FormatError(data, "holds no image or video files")
        (stage / _MANIFEST).write_text(json.dumps({"source": "opencv-doc", "files": files}, indent=1))
        if cache.exists():  # an incomplete or forced-over cache: moved aside, deleted below
            cache.rename(work / "old")
        stage.rename(cache)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return cache


# ----------------------------------------------------------------------------- splits


def _group(name: str) -> str:
    return _GROUPS.get(name, name)


def split_of(name: str) -> str:
    """The split of a photograph ``"source/file"``: ``"eval"`` if reserved, else ``"train"`` / ``"tune"``
    by a hash of its group key (deterministic, independent of every other file).

    Raises:
        InputError: the name is excluded (not a photograph) or unknown.
    """
    if name in RESERVED:
        return "eval"
    src, _, file = name.partition("/")
    known = (src == "skimage" and file in SKIMAGE_PHOTOS) or (src == "opencv" and file in OPENCV_PHOTOS)
    if not known:
        why = EXCLUDED.get(name, "not in the list of photographs")
        raise InputError(name, f"not a usable photograph ({why})")
    if name in STREET_TEXTURES:
        return "train"
    h = int(hashlib.sha256(f"{_SALT}:{_group(name)}".encode()).hexdigest()[:8], 16)
    return "tune" if h % 100 < TUNE_PERCENT else "train"


def _candidates(cache: Path | None) -> list[Photo]:
    out: list[Photo] = []
    sk = skimage_dir()
    if sk is not None:
        for file in SKIMAGE_PHOTOS + SKIMAGE_RESERVED:
            if (sk / file).is_file():
                out.append(Photo(f"skimage/{file}", sk / file))
    if cache is not None and is_fetched(cache):
        for file in OPENCV_PHOTOS + OPENCV_RESERVED:
            if file != "aloeGT.png" and (cache / file).is_file():
                out.append(Photo(f"opencv/{file}", cache / file))
    return out


def photos(split: str, cache: Path | str | None = None, strict: bool = False) -> list[Photo]:
    """The photographs of one split, sorted by name.

    Args:
        split: ``"train"``, ``"tune"`` or ``"eval"`` (module docstring).
        cache: the opencv-doc cache (default :func:`default_cache`). When it
            is not fetched, only scikit-image's photographs are returned
            (``strict=False``) — the split of each photograph stays the same.
        strict: raise instead when the opencv-doc cache is missing.

    Raises:
        InputError: an unknown split, or (``strict``) no complete opencv-doc cache.
    """
    if split not in SPLITS:
        raise InputError(None, f"split must be one of {', '.join(SPLITS)}, got {split!r}")
    c = _cache(cache)
    if strict and not is_fetched(c):
        raise InputError(c, "opencv-doc photographs are not installed: run `effiscene photos fetch`")
    return sorted((p for p in _candidates(c) if split_of(p.name) == split), key=lambda p: p.name)


def photo_paths(split: str, cache: Path | str | None = None, strict: bool = False) -> list[Path]:
    """Paths of the photographs of one split (see :func:`photos`), sorted by name.

    Every entry is an image file (jpg/png) readable by :func:`load_image`
    (or ``cv2.imread``; then BGR, maybe gray or with alpha).
    """
    return [p.path for p in photos(split, cache, strict)]


def load_image(path: Path | str) -> np.ndarray:
    """Read an image file as ``(H, W, 3)`` float32 RGB in [0, 1]: :func:`effiscene.io.read_image`."""
    from effiscene.io import read_image

    return read_image(path)


# ----------------------------------------------------------------------------- videos


def video_path(name: str, cache: Path | str | None = None) -> Path:
    """The cached file of one of :data:`VIDEOS`.

    Raises:
        InputError: an unknown video, or the cache is not fetched.
    """
    if name not in VIDEOS:
        raise InputError(name, f"unknown video (one of {', '.join(VIDEOS)})")
    c = _cache(cache)
    if not is_fetched(c) or not (c / name).is_file():
        raise InputError(c / name, "not installed: run `effiscene photos fetch`")
    return c / name


_COUNTS: dict[str, int] = {}


def video_frame_count(name: str, cache: Path | str | None = None) -> int:
    """Frames that actually decode (the container's own count can be wrong: tree.avi
    declares 444 and holds 68). Counted once per process by reading the file."""
    import cv2

    p = video_path(name, cache)
    key = str(p.resolve())
    if key not in _COUNTS:
        cap = cv2.VideoCapture(str(p))
        n = 0
        while cap.grab():
            n += 1
        cap.release()
        if n == 0:
            raise FormatError(p, "no frame can be decoded")
        _COUNTS[key] = n
    return _COUNTS[key]


def video_split_range(name: str, split: str | None = None, cache: Path | str | None = None) -> range:
    """Frame indices of a video's split: ``"train"`` the first 80 %, ``"tune"`` the rest, None all."""
    n = video_frame_count(name, cache)
    cut = int(n * VIDEO_TRAIN_FRACTION)
    if split is None:
        return range(n)
    if split == "train":
        return range(cut)
    if split == "tune":
        return range(cut, n)
    raise InputError(None, f"video split must be 'train', 'tune' or None, got {split!r}")


def video_frames(name: str, cache: Path | str | None = None, step: int = 1, max_frames: int | None = None,
                 split: str | None = None) -> Iterator[np.ndarray]:
    """Yield frames of ``vtest.avi`` / ``tree.avi`` as ``(H, W, 3)`` float32 RGB in [0, 1].

    Frames ``r[0], r[0] + step, …`` of ``r = video_split_range(name, split)``,
    at most ``max_frames`` of them. A generator: a whole video as float32 would
    take about 1 GB.
    """
    import cv2

    if step < 1:
        raise InputError(None, f"step must be >= 1, got {step}")
    r = video_split_range(name, split, cache)[::step]
    if max_frames is not None:
        r = r[: max(0, int(max_frames))]
    if len(r) == 0:
        return
    wanted = set(r)
    cap = cv2.VideoCapture(str(video_path(name, cache)))
    try:
        i = 0
        while i <= r[-1]:
            if i < r[0] or i not in wanted:
                ok = cap.grab()
            else:
                ok, frame = cap.read()
                if ok:
                    yield (frame[:, :, ::-1].astype(np.float32) / np.float32(255.0))
            if not ok:
                break
            i += 1
    finally:
        cap.release()
