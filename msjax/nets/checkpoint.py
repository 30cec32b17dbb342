"""Training checkpoints: `equinox.tree_serialise_leaves` behind a checked JSON header (no pickle).

A checkpoint is one file holding the model, its batch-norm state and the optimiser state of a
training run, written atomically (a temporary file renamed over the old one, so an interrupted
save never leaves a half-written checkpoint behind). Layout, all little-endian:

    b"MSJAXCKPT\\n"              10-byte magic
    uint64                       length H of the header
    H bytes                      UTF-8 JSON header (below)
    payload                      `eqx.tree_serialise_leaves((model, state, opt_state))`

Header: `format` (`FORMAT_VERSION`), `model` (trainer key, e.g. "flow", or null), `config`
("small" / "faithful" or null), `step` (optimiser steps taken), `leaves` (one `[path, shape,
dtype]` per array leaf of the `(model, state, opt_state)` tree, in flattening order),
`structure` (SHA-256 of `leaves`), `payload_bytes` and `payload_sha256` (so truncation and bit
rot are detected before deserialising), and `meta` (any JSON the caller passes: the trainer
stores its history and key there).

`load` checks, in order, the magic, the header, the payload length and hash, the model key and
config the caller expects, and the leaf list against the `like` trees; any failure raises
`ValueError` naming the file and the first mismatch (e.g. the leaf path whose shape differs).
Loaded arrays are bit-identical to the saved ones and take the `like` arrays' weak types
(scalars such as a fresh batch-norm counter are weakly typed; jit specialises on it and
`eqx.nn.State.set` compares it); with abstract `like` trees (`ShapeDtypeStruct`s) every
loaded array is strongly typed.
"""

import hashlib
import io
import json
import os
import pathlib
import struct
from typing import Any, NamedTuple

import equinox as eqx
import jax
import numpy as np
from jaxtyping import PyTree

from msjax import files

FORMAT_VERSION = 1
MAGIC = b"MSJAXCKPT\n"
_LEN = struct.Struct("<Q")


class Checkpoint(NamedTuple):
    """What `load` returns: the trees (same structure as the `like` trees) and the header.

    `model`, `state`, `opt_state` are the saved pytrees; `step` the optimiser steps taken;
    `meta` the caller's JSON dict; `header` the whole parsed header.
    """

    model: PyTree
    state: PyTree
    opt_state: PyTree
    step: int
    meta: dict[str, Any]
    header: dict[str, Any]


def _is_array_leaf(x: Any) -> bool:
    # Exactly the leaves `tree_serialise_leaves` writes with its default filter (arrays and
    # Python / NumPy scalars), plus abstract `ShapeDtypeStruct`s so `like` may be abstract.
    return isinstance(x, (jax.Array, np.ndarray, np.generic, jax.ShapeDtypeStruct)) or (
        isinstance(x, (bool, int, float, complex))
    )


def leaf_signature(tree: PyTree) -> list[list[Any]]:
    """One `[path, shape, dtype]` per array leaf of `tree` in flattening order (the header's
    `leaves`); non-array leaves (functions, `None`, static fields) are not serialised."""
    out: list[list[Any]] = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        if not _is_array_leaf(leaf):
            continue
        if isinstance(leaf, (bool, int, float, complex)):
            shape, dtype = [], type(leaf).__name__
        else:
            shape, dtype = list(np.shape(leaf)), str(leaf.dtype)
        out.append([jax.tree_util.keystr(path), shape, dtype])
    return out


def _named(model: PyTree, state: PyTree, opt_state: PyTree) -> dict[str, PyTree]:
    # Only for the leaf names in messages ("['model'].conv.weight"); the payload itself is the
    # tuple, whose order `tree_deserialise_leaves` needs.
    return {"model": model, "state": state, "opt_state": opt_state}


def _structure_hash(leaves: list[list[Any]]) -> str:
    return hashlib.sha256(json.dumps(leaves).encode()).hexdigest()


def save(
    path: str | os.PathLike,
    model: PyTree,
    state: PyTree,
    opt_state: PyTree,
    step: int,
    meta: dict[str, Any] | None = None,
    *,
    name: str | None = None,
    config: str | None = None,
) -> pathlib.Path:
    """Write a checkpoint of `(model, state, opt_state)` at `step` to `path`, atomically.

    Args:
        path: file to write (its folder is created); replaced atomically if it exists.
        model: the network (`equinox.Module`), any pytree of arrays.
        state: its `eqx.nn.State` (or any pytree; `None` for a stateless model).
        opt_state: the optax state.
        step: optimiser steps taken (>= 0).
        meta: JSON-serialisable extras kept in the header (history, seed, ...).
        name: trainer key of the model (e.g. "deepvio"), checked by `load(..., name=)`.
        config: "small" / "faithful", checked by `load(..., config=)`.

    Returns:
        The path written.
    """
    path = pathlib.Path(path)
    if int(step) < 0:
        raise ValueError(f"checkpoint {path}: step must be >= 0, got {step}")
    tree = (model, state, opt_state)
    buf = io.BytesIO()
    eqx.tree_serialise_leaves(buf, tree)
    payload = buf.getvalue()
    leaves = leaf_signature(_named(*tree))
    header = {
        "format": FORMAT_VERSION,
        "model": name,
        "config": config,
        "step": int(step),
        "structure": _structure_hash(leaves),
        "leaves": leaves,
        "payload_bytes": len(payload),
        "payload_sha256": hashlib.sha256(payload).hexdigest(),
        "meta": meta or {},
    }
    try:
        text = json.dumps(header).encode()
    except TypeError as e:
        raise ValueError(f"checkpoint {path}: meta is not JSON-serialisable ({e})") from None
    # A temporary sibling renamed over the old file once flushed to disk (`msjax.files`):
    # an interrupted save leaves the previous checkpoint, never a half-written one.
    files.atomic_write(path, MAGIC + _LEN.pack(len(text)) + text + payload, fsync=True)
    return path


def _read(path: pathlib.Path) -> tuple[dict[str, Any], bytes]:
    if not path.is_file():
        raise ValueError(f"checkpoint {path}: no such file")
    data = path.read_bytes()
    if not data.startswith(MAGIC):
        raise ValueError(f"checkpoint {path}: not an msjax checkpoint (bad magic bytes)")
    start = len(MAGIC) + _LEN.size
    if len(data) < start:
        raise ValueError(f"checkpoint {path}: truncated inside the header length")
    (size,) = _LEN.unpack_from(data, len(MAGIC))
    if len(data) < start + size:
        raise ValueError(
            f"checkpoint {path}: truncated header ({len(data) - start} of {size} bytes)"
        )
    try:
        header = json.loads(data[start : start + size].decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"checkpoint {path}: corrupt header ({e})") from None
    need = ("format", "step", "structure", "leaves", "payload_bytes", "payload_sha256")
    if not isinstance(header, dict) or any(k not in header for k in need):
        raise ValueError(f"checkpoint {path}: header lacks one of the fields {need}")
    if header["format"] != FORMAT_VERSION:
        raise ValueError(
            f"checkpoint {path}: format version {header['format']}, this msjax reads "
            f"{FORMAT_VERSION}"
        )
    payload = data[start + size :]
    if len(payload) != header["payload_bytes"]:
        raise ValueError(
            f"checkpoint {path}: payload is {len(payload)} bytes, header says "
            f"{header['payload_bytes']} (truncated or appended to)"
        )
    if hashlib.sha256(payload).hexdigest() != header["payload_sha256"]:
        raise ValueError(f"checkpoint {path}: payload checksum mismatch (corrupt file)")
    return header, payload


def read_header(path: str | os.PathLike) -> dict[str, Any]:
    """The parsed, verified header of the checkpoint at `path` (raises `ValueError` like
    `load` for a missing, truncated or corrupt file); loads no arrays."""
    return _read(pathlib.Path(path))[0]


def _match_weak_type(x: Any, like: Any) -> Any:
    # `np.load` cannot know that a saved scalar was weakly typed (e.g. a fresh batch-norm
    # counter). jit specialises on weak types, and `eqx.nn.State.set` compares them, so a
    # loaded tree must have the `like` tree's: `full_like` of a weak `like` is weak and keeps
    # the value exactly (same dtype).
    if isinstance(x, jax.Array) and getattr(like, "weak_type", False) and x.shape == ():
        return jax.lax.full_like(like, x)
    return x


def _first_mismatch(saved: list[list[Any]], expected: list[list[Any]]) -> str:
    for i, (s, e) in enumerate(zip(saved, expected, strict=False)):
        if s != e:
            return (
                f"leaf {i} is {s[0]} shape {tuple(s[1])} {s[2]} in the file but "
                f"{e[0]} shape {tuple(e[1])} {e[2]} in the model given"
            )
    return f"the file has {len(saved)} array leaves, the model given has {len(expected)}"


def load(
    path: str | os.PathLike,
    like_model: PyTree,
    like_state: PyTree,
    like_opt_state: PyTree,
    *,
    name: str | None = None,
    config: str | None = None,
) -> Checkpoint:
    """Read a checkpoint written by `save` into trees shaped like the `like_*` ones.

    Args:
        path: the checkpoint file.
        like_model, like_state, like_opt_state: trees of the same structure, shapes and dtypes
            as the saved ones (values ignored; arrays or `jax.ShapeDtypeStruct`s), e.g. from
            the same `make(config, key=...)` and `optimizer.init`.
        name: expected trainer key; `None` skips the check.
        config: expected configuration; `None` skips the check.

    Returns:
        `Checkpoint(model, state, opt_state, step, meta, header)`; arrays are bit-identical
        to the saved ones.

    Raises:
        ValueError: missing, truncated or corrupt file, another format version, another model
            key or config, or a leaf whose path, shape or dtype differs (named in the message).
    """
    path = pathlib.Path(path)
    header, payload = _read(path)
    for what, want in (("model", name), ("config", config)):
        if want is not None and header.get(what) != want:
            raise ValueError(
                f"checkpoint {path}: saved for {what} {header.get(what)!r}, expected {want!r}"
            )
    like = (like_model, like_state, like_opt_state)
    expected = leaf_signature(_named(*like))
    if header["structure"] != _structure_hash(expected):
        raise ValueError(
            f"checkpoint {path}: does not match the model given: "
            + _first_mismatch(header["leaves"], expected)
        )
    loaded = eqx.tree_deserialise_leaves(io.BytesIO(payload), like)
    model, state, opt_state = jax.tree.map(_match_weak_type, loaded, like)
    return Checkpoint(model, state, opt_state, int(header["step"]), header.get("meta", {}), header)
