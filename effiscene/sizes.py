"""Image sizes written as ``HxW`` text (``"256x832"``), the one parser every command uses."""

from __future__ import annotations

__all__ = ["parse_hw", "format_hw"]


def parse_hw(text: str, what: str = "size") -> tuple[int, int]:
    """``"256x832"`` (or ``"256×832"``) → ``(256, 832)``, height first.

    Raises ``ValueError`` naming ``what`` (e.g. ``"--size"``) on anything that is
    not two positive integers joined by ``x``.
    """
    parts = str(text).strip().lower().replace("×", "x").split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise ValueError(f"{what} must be HxW, e.g. 256x832, got {text!r}")
    h, w = int(parts[0]), int(parts[1])
    if h <= 0 or w <= 0:
        raise ValueError(f"{what} must have positive sides, got {text!r}")
    return h, w


def format_hw(hw) -> str:
    """``(256, 832)`` → ``"256x832"``."""
    return f"{int(hw[0])}x{int(hw[1])}"
