"""Command-line values more than one part's CLI takes; a bad one is a one-line UserError."""
from __future__ import annotations

from proteus_edge.core.errors import UserError


def parse_size(text: str, flag: str = "--size", minimum: int = 8) -> tuple[int, int]:
    """An image size in pixels, 'WIDTHxHEIGHT' or 'N' (square) -> (width, height), each at
    least `minimum`."""
    try:
        parts = [int(p) for p in str(text).lower().split("x")]
    except ValueError:
        parts = []
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2 or min(parts) < minimum:
        raise UserError(f"{flag} must be N or WxH pixels (at least {minimum}), got {text!r}")
    return parts[0], parts[1]
