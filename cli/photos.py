"""``effiscene photos fetch|list``: the real photographs of :mod:`effiscene.data.photos`."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from effiscene.cli._common import JsonOpt, console, guarded, write_json

__all__ = ["register", "fetch_command", "list_command"]

HELP = """Real photographs and videos for training, tuning and the real-image checks.

fetch: install opencv-doc's example images and videos (apt-get download + dpkg -x, about 20 MB kept) into the cache. list: the photographs of a split. The 'eval' split is reserved: evaluation only, never train, tune or pick checkpoints on it.
"""

CacheOpt = Annotated[
    Optional[Path],
    typer.Option("--cache", help="Photo cache folder (default: $EFFISCENE_DATA/photos, else data/photos/ of "
                 "the checkout, else ~/.cache/effiscene/photos)."),
]


def fetch_command(
    cache: CacheOpt = None,
    source: Annotated[
        Optional[Path], typer.Option("--from", help="Use this opencv-doc .deb or unpacked folder, not apt-get.")
    ] = None,
    force: Annotated[bool, typer.Option("--force", help="Fetch again even when the cache is complete.")] = False,
) -> None:
    """Install opencv-doc's example photographs and videos into the cache (skipped when complete).

    Example: effiscene photos fetch --cache data/photos
    """
    from effiscene.data.photos import cached_files, default_cache, fetch_opencv_doc, is_fetched

    target = default_cache() if cache is None else cache
    was = is_fetched(target)
    out = fetch_opencv_doc(target, source=source, force=force)
    n = len(cached_files(out))
    verb = "already installed" if was and not force else "installed"
    console.print(f"{n} opencv-doc files {verb} in {out}", highlight=False)


def list_command(
    split: Annotated[Optional[str], typer.Option("--split", help="train, tune or eval (default: all three).")] = None,
    cache: CacheOpt = None,
    json_path: JsonOpt = None,
) -> None:
    """List the photographs of a split (name and file), and the video frames of train / tune.

    Example: effiscene photos list --split tune
    """
    from effiscene.data import photos as P

    splits = P.SPLITS if split is None else (split,)
    out: dict = {"cache": str(P.default_cache() if cache is None else cache),
                 "opencv_doc": P.is_fetched(cache), "splits": {}, "videos": {}}
    for s in splits:
        ph = P.photos(s, cache)
        out["splits"][s] = {p.name: str(p.path) for p in ph}
        console.print(f"{s}: {len(ph)} photographs", highlight=False)
        for p in ph:
            console.print(f"  {p.name}  {p.path}", highlight=False, soft_wrap=True)
    if out["opencv_doc"]:
        for v in P.VIDEOS:
            if v not in P.cached_files(cache):
                console.print(f"video {v}: not in this opencv-doc", highlight=False)
                continue
            rng = {s: P.video_split_range(v, s, cache) for s in ("train", "tune")}
            out["videos"][v] = {s: [r.start, r.stop] for s, r in rng.items()}
            console.print(f"video {v}: train frames {rng['train'].start}-{rng['train'].stop - 1}, "
                          f"tune frames {rng['tune'].start}-{rng['tune'].stop - 1}", highlight=False)
    else:
        console.print("opencv-doc is not installed (only scikit-image's photographs): run `effiscene photos fetch`",
                      highlight=False)
    if json_path is not None:
        write_json(json_path, out)


def register(app: typer.Typer) -> None:
    """Add ``photos fetch|list`` to the ``effiscene`` app."""
    sub = typer.Typer(help=HELP, no_args_is_help=True)
    sub.command("fetch")(guarded(fetch_command))
    sub.command("list")(guarded(list_command))
    app.add_typer(sub, name="photos")
