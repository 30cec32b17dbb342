"""The pinned versions CI tests (`constraints.txt`): check them, or write them anew.

    python .ci/pins.py check    # exit 1, listing each difference, unless the installed
                                # distributions are exactly the pinned ones
    python .ci/pins.py freeze   # rewrite constraints.txt from this environment

To move the pins forward (documented in the README):

    python -m pip install --upgrade -e ".[dev]"   # newest versions pyproject.toml allows
    python .ci/pins.py freeze                      # record them
    bash .ci/run                                   # and show they pass, before committing
"""

import pathlib
import re
import sys
from importlib import metadata

ROOT = pathlib.Path(__file__).resolve().parents[1]
CONSTRAINTS = ROOT / "constraints.txt"
# Not pinned: the project itself, and the installer (.ci/run upgrades pip first).
UNPINNED = {"msjax", "pip", "setuptools", "wheel"}
HEADER = (
    "# The versions CI tests (`.ci/run` and the README's install command use this file).\n"
    "# Written by `python .ci/pins.py freeze`; checked by `python .ci/pins.py check`.\n"
)


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def installed() -> dict[str, str]:
    out = {}
    for dist in metadata.distributions():
        name = dist.metadata["Name"]
        if name and _norm(name) not in UNPINNED:
            out[_norm(name)] = dist.version
    return out


def pinned() -> dict[str, str]:
    out = {}
    for number, line in enumerate(CONSTRAINTS.read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        match = re.fullmatch(r"([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;]+)", line)
        if match is None:
            raise SystemExit(f"{CONSTRAINTS}:{number}: not a 'name==version' pin: {line!r}")
        out[_norm(match[1])] = match[2]
    return out


def check() -> int:
    have, want = installed(), pinned()
    problems = [
        f"{name}: installed {have.get(name, 'nothing')}, pinned {version}"
        for name, version in sorted(want.items())
        if have.get(name) != version
    ]
    extra = sorted(have.keys() - want.keys())
    problems += [f"{name}: installed {have[name]}, not pinned" for name in extra]
    if problems:
        print(f"installed versions differ from {CONSTRAINTS.name}:", file=sys.stderr)
        for p in problems:
            print(f"  {p}", file=sys.stderr)
        return 1
    print(f"{len(want)} installed distributions match {CONSTRAINTS.name}")
    return 0


def freeze() -> int:
    lines = [f"{name}=={version}" for name, version in sorted(installed().items())]
    CONSTRAINTS.write_text(HEADER + "\n".join(lines) + "\n")
    print(f"wrote {len(lines)} pins to {CONSTRAINTS}")
    return 0


if __name__ == "__main__":
    commands = {"check": check, "freeze": freeze}
    if len(sys.argv) != 2 or sys.argv[1] not in commands:
        raise SystemExit("usage: python .ci/pins.py check|freeze")
    sys.exit(commands[sys.argv[1]]())
