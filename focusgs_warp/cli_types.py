"""argparse ``type=`` parsers shared by the commands: a bad value is an argparse error (exit 2, one line)."""

from __future__ import annotations

import argparse

from focusgs_warp.configs import ROWS


def count(minimum: int):
    """An int >= ``minimum``."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an int >= {minimum}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected an int >= {minimum}, got {value}")
        return value
    return parse


def counts(minimum: int):
    """A comma-separated list of ints >= ``minimum`` (e.g. thread counts '1,2'), in order, without repeats."""
    one = count(minimum)

    def parse(text: str) -> list[int]:
        values = [one(v.strip()) for v in text.split(",") if v.strip()]
        if not values:
            raise argparse.ArgumentTypeError(f"expected a comma-separated list of ints >= {minimum}, got {text!r}")
        return list(dict.fromkeys(values))
    return parse


def size_hw(text: str) -> tuple[int, int]:
    """'224x400' -> (224, 400); H and W at least 16 pixels."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW like 224x400, got {text!r}") from None
    if h < 16 or w < 16:
        raise argparse.ArgumentTypeError(f"expected H, W >= 16, got {text!r}")
    return h, w


def names_in(text: str, allowed, what: str) -> list[str]:
    """The comma-separated names of ``text``, each one of ``allowed`` (``what``: "row", "tile test", ...)."""
    names = [r.strip() for r in text.split(",") if r.strip()]
    unknown = [r for r in names if r not in allowed]
    if not names or unknown:
        raise argparse.ArgumentTypeError(f"unknown {what}(s) {unknown or [text]}; expected a comma-separated list of "
                                         f"{', '.join(allowed)}")
    return names


def rows(text: str) -> str:
    """Comma-separated table rows of :data:`focusgs_warp.configs.ROWS` (returned unchanged)."""
    names_in(text, ROWS, "row")
    return text


def letters(choices: str):
    """A non-empty string of letters out of ``choices`` (e.g. benchmark cases 'ab')."""
    def parse(text: str) -> str:
        bad = sorted(set(text) - set(choices))
        if not text or bad:
            raise argparse.ArgumentTypeError(f"expected letters out of {choices!r}, got {text!r}")
        return text
    return parse


__all__ = ["count", "counts", "letters", "names_in", "rows", "size_hw"]
