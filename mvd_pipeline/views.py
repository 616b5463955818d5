"""Camera (view) names: `--views a,b` parsed once into a tuple, and the one check of a choice of
views against the cameras there are (a task's, a dataset's or a model's)."""

from __future__ import annotations

from collections.abc import Sequence

from mvd_pipeline.errors import UserError


def parse_views(text: str | Sequence[str] | None) -> tuple[str, ...] | None:
    """`"a,b"` (or a list from a recipe file) -> ("a", "b"); None stays None (the default cameras)."""
    if text is None:
        return None
    names = text.split(",") if isinstance(text, str) else text
    if not all(isinstance(v, str) for v in names):
        raise UserError(f'views {list(names)!r} must be camera names, e.g. views = ["front", "side"]')
    return tuple(v.strip() for v in names if v.strip())


def check_views(chosen: Sequence[str], available: Sequence[str], owner: str, fix: str) -> tuple[str, ...]:
    """`chosen` as a tuple if it names at least one camera of `available`, each once; else one line
    naming the problem, `owner`'s cameras and `fix`."""
    if isinstance(chosen, str):
        raise TypeError(f"views must be a sequence of camera names, not the string {chosen!r}; use parse_views")
    chosen = tuple(chosen)
    cameras = ", ".join(available) or "none"
    unknown = [v for v in chosen if v not in available]
    if unknown:
        raise UserError(f"{owner} has no camera {unknown[0]!r}; its cameras are {cameras}: {fix}")
    if not chosen:
        raise UserError(f"no camera chosen; {owner}'s cameras are {cameras}: name at least one")
    if len(set(chosen)) != len(chosen):
        raise UserError(f"views {list(chosen)} name a camera twice; {owner}'s cameras are {cameras}: name each once")
    return chosen
