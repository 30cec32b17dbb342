"""The one status vocabulary of msjax (DESIGN.md §15): named integer codes inside jit.

Inside `jit` a result that can fail carries a status, an integer array, never an exception; at
the Python boundary the same codes have names (the JSON names of the reports) and messages, and
`check` turns a bad status into an exception when the caller wants one (`equinox.error_if`,
which works inside and outside `jit`).

Two kinds of vocabulary:
- `Status`: exactly one outcome per result. Subclass it with `Code(value, message)` class
  attributes, values 0, 1, 2, ... in order, 0 the success:

      class RansacStatus(Status):
          successful = Code(0, "")
          no_consensus = Code(1, "no hypothesis reached min_inliers inliers")

  A code is an `int`, so `jnp.where(ok, RansacStatus.successful, RansacStatus.no_consensus)` and
  `result.status == RansacStatus.successful` work on (batched) arrays as they are.
- `Flags`: several things can happen at once (e.g. an ESKF step whose IMU sample was skipped and
  whose measurement was gated): codes are distinct powers of two, 0 means nothing happened, and a
  status is their bitwise OR.

`names()`, `name(code)`, `message(code)` and `counts(statuses)` (`{name: count}`, the JSON
mapping) are the same for every vocabulary.
"""

from typing import Any, ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike


class Code(int):
    """A status code: an `int` with a `message` (and, in its vocabulary, a `name`)."""

    message: str
    name: str

    def __new__(cls, value: int, message: str = "") -> "Code":
        code = super().__new__(cls, value)
        code.message = message
        code.name = ""
        return code

    def __repr__(self) -> str:
        return f"<{self.name or 'code'}: {int(self)}>"


class _Vocabulary:
    _codes: ClassVar[tuple[Code, ...]] = ()

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        codes = []
        for key, value in vars(cls).items():
            if isinstance(value, Code):
                value.name = key
                codes.append(value)
        cls._codes = tuple(codes)
        cls._validate()

    @classmethod
    def _validate(cls) -> None:
        raise NotImplementedError

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """The names of the codes, in their order."""
        return tuple(c.name for c in cls._codes)

    @classmethod
    def by_value(cls) -> dict[int, str]:
        """`{value: name}` of every code."""
        return {int(c): c.name for c in cls._codes}

    @classmethod
    def code(cls, value: int) -> Code:
        """The `Code` of an integer value (`ValueError` if there is none)."""
        for c in cls._codes:
            if int(c) == int(value):
                return c
        raise ValueError(f"{cls.__name__} has no code {int(value)}")

    @classmethod
    def message(cls, value: int) -> str:
        """The message of the code `value`."""
        return cls.code(value).message


class Status(_Vocabulary):
    """Base of a one-outcome vocabulary (module docstring); code 0 is the success."""

    @classmethod
    def _validate(cls) -> None:
        values = [int(c) for c in cls._codes]
        if values != list(range(len(values))):
            raise TypeError(f"{cls.__name__}: codes must be 0, 1, 2, ... in order, got {values}")

    @classmethod
    def name(cls, value: int) -> str:
        """The name of the code `value`."""
        return cls.code(value).name

    @classmethod
    def counts(cls, statuses: ArrayLike) -> dict[str, int]:
        """`{name: count}` of the codes in `statuses` (only those present), the JSON mapping."""
        values, counts = np.unique(np.asarray(statuses).astype(int), return_counts=True)
        return {cls.name(int(v)): int(n) for v, n in zip(values, counts, strict=True)}

    @classmethod
    def check(cls, x: Any, statuses: ArrayLike, what: str = "") -> Any:
        """`x`, raising (`equinox.error_if`, inside or outside jit) where a status is not 0."""
        prefix = f"{what}: " if what else ""
        return eqx.error_if(x, statuses != 0, f"{prefix}{cls.__name__} is not {cls._codes[0].name}")


class Flags(_Vocabulary):
    """Base of a bit-flag vocabulary (module docstring); 0 means no flag is set."""

    @classmethod
    def _validate(cls) -> None:
        values = [int(c) for c in cls._codes]
        bits = [v > 0 and v & (v - 1) == 0 for v in values]
        if not all(bits) or len(set(values)) != len(values):
            raise TypeError(f"{cls.__name__}: flags must be distinct powers of two, got {values}")

    @classmethod
    def names_of(cls, status: int) -> tuple[str, ...]:
        """The names of the flags set in one status."""
        return tuple(c.name for c in cls._codes if int(status) & int(c))

    @classmethod
    def counts(cls, statuses: ArrayLike) -> dict[str, int]:
        """`{name: number of statuses with that flag set}` for every flag, the JSON mapping."""
        s = np.asarray(statuses).astype(int)
        return {c.name: int(np.sum((s & int(c)) != 0)) for c in cls._codes}

    @classmethod
    def check(cls, x: Any, statuses: ArrayLike, what: str = "", *, allowed: int = 0) -> Any:
        """`x`, raising (`equinox.error_if`) where a status has a flag outside `allowed`."""
        prefix = f"{what}: " if what else ""
        bad = (jnp.asarray(statuses) & ~int(allowed)) != 0
        return eqx.error_if(x, bad, f"{prefix}{cls.__name__} flag set")


__all__ = ["Code", "Flags", "Status"]
