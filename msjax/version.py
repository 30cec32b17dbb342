"""The version of msjax (kept equal to pyproject.toml's; the lowest floor, so files can read it)."""

__version__ = "0.1.0"
