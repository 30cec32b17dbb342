"""The argparse types every `msjax` command shares: bounded integers and floats that reject NaN,
Inf and out-of-range values, grid names, resolutions, and the one-line-error parser."""

import argparse
import math
from collections.abc import Callable
from typing import NoReturn

MAX_DURATION = 3600.0
"""Longest synthetic sequence, s (`--duration`): an hour at 20 fps is 72 000 rendered frames."""


MAX_SIDE = 4096
"""Largest side of a synthetic `--resolution`, px."""


MAX_SEED = 2**32 - 1
"""Largest `--seed` (seeds are non-negative 32-bit integers)."""


def int_range(lo: int | None = None, hi: int | None = None) -> Callable[[str], int]:
    """An argparse type: an integer in `[lo, hi]` (either bound may be None)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if lo is not None and value < lo:
            raise argparse.ArgumentTypeError(f"must be >= {lo}, got {value}")
        if hi is not None and value > hi:
            raise argparse.ArgumentTypeError(f"must be <= {hi}, got {value}")
        return value

    parse.__name__ = "integer"
    return parse


positive_int = int_range(1)
"""An argparse type: an integer >= 1."""


seed_int = int_range(0, MAX_SEED)
"""An argparse type: a seed, an integer in [0, 2**32 - 1]."""


def finite_float(
    lo: float | None = None, hi: float | None = None, *, above: bool = False, below: bool = False
) -> Callable[[str], float]:
    """An argparse type: a finite float (never NaN or Inf) in `[lo, hi]`.

    `above=True` makes the lower bound strict (`> lo`), `below=True` the upper one (`< hi`).
    """

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
        if lo is not None and (value <= lo if above else value < lo):
            raise argparse.ArgumentTypeError(f"must be {'>' if above else '>='} {lo:g}, "
                                             f"got {text}")  # fmt: skip
        if hi is not None and (value >= hi if below else value > hi):
            raise argparse.ArgumentTypeError(f"must be {'<' if below else '<='} {hi:g}, "
                                             f"got {text}")  # fmt: skip
        return value

    parse.__name__ = "number"
    return parse


positive_float = finite_float(0.0, above=True)
"""An argparse type: a finite float > 0."""


duration_float = finite_float(0.0, MAX_DURATION, above=True)
"""An argparse type: a synthetic sequence duration, s, in (0, `MAX_DURATION`]."""


def grid_name(text: str) -> str:
    """An argparse type: the name of a synthetic grid sequence (`msjax.data.synthetic.GRID`)."""
    from msjax.data import synthetic

    if text not in synthetic.GRID:
        raise argparse.ArgumentTypeError(
            f"unknown sequence {text!r}; valid names: traj{{1-4}}-{{none,visible,thermal,both}}"
            "-{empty,objects}, e.g. traj1-none-empty"
        )
    return text


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors (`msjax run: argument --seed: ...`), exit code 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: {' '.join(message.split())} (see {self.prog} --help)\n")


def resolution(text: str) -> tuple[int, int]:
    """An argparse type: `WxH` in pixels, each side in [16, `MAX_SIDE`]."""
    parts = text.strip().lower().split("x")
    try:
        if len(parts) != 2:
            raise ValueError
        w, h = (int(v) for v in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"resolution must be WIDTHxHEIGHT like 640x480, got {text!r}"
        ) from None
    if not (16 <= w <= MAX_SIDE and 16 <= h <= MAX_SIDE):
        raise argparse.ArgumentTypeError(
            f"resolution sides must be 16 to {MAX_SIDE} px, got {text!r}"
        )
    return w, h


def one_line(exc: BaseException) -> str:
    """The message of `exc` on one line (an `OSError` as `<file>: <reason>`)."""
    if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        text = f"{exc.filename}: {exc.strerror}"
    else:
        text = str(exc) or type(exc).__name__
    return " ".join(text.split())
