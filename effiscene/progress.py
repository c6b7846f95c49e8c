"""Progress reporting shared by the library's long loops (no rich import needed).

Library functions that loop over a dataset take ``progress``: ``None``, a
``rich.progress.Progress`` (the CLI passes ``cli._common.make_progress()``),
or any callable ``f(done, total, name)``. :func:`reporter` turns each into the
callable form.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

__all__ = ["reporter"]


def reporter(progress: Any, description: str, total: int) -> Callable[[int, int, str], None]:
    """``progress`` (None, a rich ``Progress`` or ``f(done, total, name)``) as ``f(done, total, name)``.

    A rich Progress gets a new task named ``description`` with ``total`` steps
    and a ``status`` field showing the current item's name.
    """
    if progress is None:
        return lambda done, n, name: None
    if hasattr(progress, "add_task"):
        task = progress.add_task(description, total=total, status="")
        return lambda done, n, name: progress.update(task, completed=done, total=n, status=name)
    if callable(progress):
        return progress
    raise TypeError(f"progress must be a rich Progress, a callable or None, got {type(progress).__name__}")
