"""The Python-boundary error vocabulary shared by every floor (DESIGN.md §15).

Inside jit a failure is a status code (each algorithm's `eqx.Enumeration`); at the Python
boundary (files, arguments, containers built by hand) it is one of these exceptions, whose
message is one line naming the input (file and line, field or frame) and what is wrong.

- `InputError`: the caller's input is wrong. The command line prints the message on one line
  and exits with code 2. Subclasses name the kind of input (`DataFormatError` for a
  malformed file, `msjax.eval.AssociationError` for trajectories that do not pair up).
- `OutputError`: an output path would overwrite or mix with something the user owns (exit 2).

Anything else escaping a command is an internal failure: exit 1 with a short message, the
traceback only under `--debug` or `MSJAX_DEBUG=1`.
"""


import dataclasses
from collections.abc import Iterable


class InputError(ValueError):
    """Bad input at the Python boundary; the message names the input and the problem."""


class DataFormatError(InputError):
    """A data file is malformed; the message names the file and, for text, the 1-based line."""


class OutputError(InputError):
    """An output would overwrite or mix with a file or folder the user owns."""


def check_fields(options_class: type, names: Iterable[str], what: str) -> None:
    """Raise `InputError` naming the `names` that are no field of the dataclass `options_class`
    (`what`: e.g. "VO option"), before a constructor's own, less clear, `TypeError`."""
    unknown = sorted(set(names) - {f.name for f in dataclasses.fields(options_class)})
    if unknown:
        raise InputError(f"unknown {what}(s) {', '.join(unknown)}")


__all__ = ["DataFormatError", "InputError", "OutputError", "check_fields"]
