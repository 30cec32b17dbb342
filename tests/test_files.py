"""`msjax.files`: atomic files and folders, output-folder ownership, corrupt cache entries."""

import json
import pathlib

import numpy as np
import pytest

from msjax import files
from msjax.errors import OutputError


class _Boom(Exception):
    pass


def test_atomic_write_leaves_no_partial_file_when_the_writer_raises(tmp_path):
    path = tmp_path / "out.txt"
    with pytest.raises(_Boom), files.atomic_open(path, "w") as f:
        f.write("half")
        raise _Boom
    assert list(tmp_path.iterdir()) == []  # neither the file nor a temporary one
    files.atomic_write(path, "old\n")
    with pytest.raises(_Boom), files.atomic_open(path, "wb") as f:
        f.write(b"new, half")
        raise _Boom
    assert path.read_text() == "old\n" and list(tmp_path.iterdir()) == [path]
    with pytest.raises(KeyboardInterrupt), files.atomic_path(path) as tmp:
        tmp.write_text("interrupted")
        raise KeyboardInterrupt
    assert path.read_text() == "old\n" and list(tmp_path.iterdir()) == [path]
    files.atomic_write(tmp_path / "sub" / "b.bin", b"\x00\x01")  # folder created
    assert (tmp_path / "sub" / "b.bin").read_bytes() == b"\x00\x01"


def test_atomic_dir_replaces_own_output_as_a_whole_and_refuses_foreign(tmp_path):
    out = tmp_path / "out"
    with files.atomic_dir(out, command="run") as tmp:
        (tmp / "a.txt").write_text("1")
        (tmp / "stale.txt").write_text("from the first run")
    assert files.read_marker(out)["command"] == "run"
    # Its own earlier output: replaced as a whole without a flag, no stale file left.
    with files.atomic_dir(out, command="run") as tmp:
        (tmp / "a.txt").write_text("2")
    assert sorted(p.name for p in out.iterdir()) == [files.MARKER, "a.txt"]
    assert (out / "a.txt").read_text() == "2"
    # A writer that fails leaves the earlier output untouched and no temporary folder.
    with pytest.raises(_Boom), files.atomic_dir(out, command="run") as tmp:
        (tmp / "a.txt").write_text("3")
        raise _Boom
    assert (out / "a.txt").read_text() == "2"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    # Another command's output, and a folder msjax did not write: refused without overwrite.
    with pytest.raises(OutputError, match="msjax run"):
        files.check_output_dir(out, command="simulate")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("precious")
    with pytest.raises(OutputError, match="--out .*mine: is a non-empty folder msjax did not"):
        files.check_output_dir(mine, command="run")
    assert (mine / "thesis.tex").exists()
    with files.atomic_dir(mine, command="run", overwrite=True) as tmp:
        (tmp / "a.txt").write_text("new")
    assert sorted(p.name for p in mine.iterdir()) == [files.MARKER, "a.txt"]


def test_check_output_dir_bad_paths(tmp_path, monkeypatch):
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputError, match="is a file, not a folder"):
        files.check_output_dir(tmp_path / "file", command="run")
    with pytest.raises(OutputError, match="is a file, not a folder"):
        files.check_output_dir(tmp_path / "file" / "sub", command="run")
    data = tmp_path / "data"
    (data / "seq").mkdir(parents=True)
    with pytest.raises(OutputError, match="holds the input"):
        files.check_output_dir(data, command="run", overwrite=True, inputs=[data / "seq"])
    # Nor inside an input folder (new or existing, even with overwrite): it would mix with it.
    for inside in (data / "seq" / "results", data / "seq" / "a" / "b"):
        with pytest.raises(OutputError, match="is inside the input folder"):
            files.check_output_dir(inside, command="run", overwrite=True, inputs=[data / "seq"])
    assert not (data / "seq" / "results").exists()
    monkeypatch.chdir(data)  # never the current folder or one above it, even with overwrite
    with pytest.raises(OutputError, match="current folder"):
        files.check_output_dir(tmp_path, command="run", overwrite=True)
    assert files.check_output_dir(tmp_path / "new" / "deeper", command="run").name == "deeper"


def test_prepare_output_dir_empties_or_keeps(tmp_path):
    out = files.prepare_output_dir(tmp_path / "t", command="train")
    (out / "all.eqx").write_bytes(b"ckpt")
    files.prepare_output_dir(out, command="train", keep=True)  # resume: kept
    assert (out / "all.eqx").exists()
    files.prepare_output_dir(out, command="train")  # a new run: replaced as a whole
    assert [p.name for p in out.iterdir()] == [files.MARKER]


def test_check_output_file(tmp_path):
    ref = tmp_path / "ref.txt"
    ref.write_text("0 0 0 0 0 0 0 1\n")
    with pytest.raises(OutputError, match="is the input"):
        files.check_output_file(ref, what="--json", inputs=[ref], overwrite=True)
    with pytest.raises(OutputError, match="is a folder"):
        files.check_output_file(tmp_path, what="--json")
    with pytest.raises(OutputError, match="--json .*ref.txt: exists and msjax did not write"):
        files.check_output_file(ref, what="--json")
    assert files.check_output_file(ref, what="--json", overwrite=True) == ref
    own = tmp_path / "own.json"
    files.atomic_write(own, json.dumps(files.mark_json({"a": 1}, "eval")))
    assert files.is_own_file(own) and files.check_output_file(own, what="--json") == own
    png = b"\x89PNG\r\n\x1a\n" + b"\x00\x00\x00\x0dIHDR" + bytes(13) + b"\x00\x00\x00\x00"
    plain = tmp_path / "plain.png"
    plain.write_bytes(png + b"\x00\x00\x00\x00IEND\xaeB`\x82")
    marked = tmp_path / "marked.png"
    marked.write_bytes(files.mark_png(plain.read_bytes(), "eval"))
    assert files.is_own_file(marked) and not files.is_own_file(plain)
    assert not files.is_own_file(ref)


def test_corrupt_pairs_cache_entry_is_rebuilt(tmp_path, monkeypatch):
    """nets.data's pairs cache: a garbage .npz is reported once, deleted and rebuilt."""
    from msjax.nets import data

    monkeypatch.setenv("MSJAX_CACHE", str(tmp_path))
    built = []

    def build(name, seed, duration, resolution, cache):
        built.append(name)
        return {"x": np.arange(3.0, dtype=np.float32)}

    monkeypatch.setattr(data, "_build", build)
    load = data._load_or_build
    assert load("traj1-none-empty", 0, 1.0, (32, 24), True)["x"].tolist() == [0.0, 1.0, 2.0]
    (path,) = (tmp_path / "nets").iterdir()
    assert load("traj1-none-empty", 0, 1.0, (32, 24), True)["x"].shape == (3,)
    assert len(built) == 1  # the second call read the cache
    path.write_bytes(path.read_bytes()[:40])  # truncated
    with pytest.warns(files.CacheWarning, match="corrupt cache entry .*pairs-"):
        assert load("traj1-none-empty", 0, 1.0, (32, 24), True)["x"].shape == (3,)
    assert len(built) == 2
    with np.load(path) as f:  # rebuilt: a good entry again, read without a warning
        assert f["x"].tolist() == [0.0, 1.0, 2.0]
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temporary file left


def test_corrupt_rendered_frame_is_rebuilt(tmp_path, monkeypatch):
    """synthetic's frame cache: a garbage PNG is reported once, deleted and rendered again."""
    from msjax.data import synthetic

    monkeypatch.setenv("MSJAX_CACHE", str(tmp_path))
    renders = []

    def render(self, index, *, clean=False):
        renders.append(index)
        return {c: np.full((h, w), 7, np.uint8) for c, (_, _, (w, h), _) in self.rig.items()}

    monkeypatch.setattr(synthetic.World, "_render", render)
    # The arguments of tests/data/test_synthetic.py's cache test: its compilations are shared.
    seq = synthetic.sequence("traj4-both-objects", duration=0.2, resolution=(96, 72))
    assert int(seq.cameras["visible_left"].images[0][0, 0]) == 7
    (entry,) = tmp_path.glob("synthetic/*/visible_left/000000.png")
    entry.write_bytes(b"not a png")
    again = synthetic.sequence("traj4-both-objects", duration=0.2, resolution=(96, 72))
    with pytest.warns(files.CacheWarning, match="000000.png .*unreadable"):
        assert again.cameras["visible_left"].images[0].shape == (72, 96)
    assert renders == [0, 0]
    assert entry.read_bytes().startswith(b"\x89PNG")
    assert not [p for p in entry.parent.iterdir() if ".tmp-" in p.name]


def test_replacing_a_folder_keeps_other_msjax_outputs_inside_it(tmp_path):
    """`msjax train`'s default `msjax-out/train/MODEL` lies inside `msjax run`'s `msjax-out`:
    replacing either as a whole must not delete the other."""
    out = tmp_path / "msjax-out"
    with files.atomic_dir(out, command="run") as tmp:
        (tmp / "old.tum").write_text("1")
    flow = files.prepare_output_dir(out / "train" / "flow", command="train")
    (flow / "flow.eqx").write_bytes(b"weights")
    assert files.nested_outputs(out) == [pathlib.Path("train/flow")]
    with files.atomic_dir(out, command="run") as tmp:
        (tmp / "new.tum").write_text("2")
    assert not (out / "old.tum").exists() and (out / "new.tum").exists()
    assert (flow / "flow.eqx").read_bytes() == b"weights"
    (out / "train" / "loose.txt").write_text("x")
    files.prepare_output_dir(out, command="run")
    assert sorted(p.name for p in out.iterdir()) == [files.MARKER, "train"]
    assert sorted(p.name for p in (out / "train").iterdir()) == ["flow"]
    assert (flow / "flow.eqx").exists()
