"""Fuzz tests of every file reader (DESIGN.md §15, issue 13 item 7).

Each reader gets random bytes, truncations of a valid file, NaN / Inf / huge (1e308, 1e400) and
non-numeric fields, rows with a column dropped or added, duplicated and swapped (decreasing)
rows, junk lines, gzip-compressed variants, and the valid file itself. The contract: either a
documented error, `InputError` (`DataFormatError` is one) or `FileNotFoundError`, whose message
is one line naming the file, or a result that satisfies the reader's documented invariants
(finite values, strictly increasing times, unit quaternions) — never another exception.

Files live in one module-scoped folder (hypothesis runs many examples per test function, so it
cannot use function-scoped fixtures); each example overwrites the file it fuzzes.
"""

import gzip
import io
import os
import pickle

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from msjax.data import (
    CameraStream,
    GroundTruth,
    ImuData,
    LazyImages,
    Sequence,
    Trajectory,
    euroc,
    kitti,
    ms2,
    tno,
    tum,
)
from msjax.data._text import read_table
from msjax.errors import InputError
from msjax.geometry import se3
from msjax.geometry.camera import PinholeCamera

FUZZ = settings(
    max_examples=40,
    deadline=None,
    derandomize=True,  # reproducible on CI; the strategies below still cover every mutation
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
ALLOWED = (InputError, FileNotFoundError)
TOKENS = ["nan", "NaN", "inf", "-Infinity", "1e308", "-1e308", "1e400", "-1e400", "1e-400", "",
          "abc", "0x1f", "1_0", "9" * 25, "-0", "1e5", "٣", "\x00", "1,5"]  # fmt: skip


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")


# --------------------------------------------------------------------------- mutations


@st.composite
def mutated(draw, valid: str, delimiter: str | None = None) -> bytes:
    """Bytes of a file derived from the text `valid` by one (or no) corruption."""
    kind = draw(st.sampled_from(
        ["valid", "bytes", "truncate", "token", "drop_field", "add_field", "duplicate", "swap",
         "junk_line", "empty"]
    ))  # fmt: skip
    if kind == "bytes":
        return draw(st.binary(max_size=300))
    if kind == "truncate":
        raw = valid.encode()
        return raw[: draw(st.integers(0, len(raw)))]
    if kind == "empty":
        return b""
    lines = valid.splitlines()
    data = [i for i, line in enumerate(lines) if line.strip() and not line.startswith("#")]
    if kind == "valid" or not data:
        return valid.encode()
    i = draw(st.sampled_from(data))
    sep = delimiter or " "
    fields = lines[i].split(delimiter)
    if kind == "token":
        fields[draw(st.integers(0, len(fields) - 1))] = draw(st.sampled_from(TOKENS))
        lines[i] = sep.join(fields)
    elif kind == "drop_field" and len(fields) > 1:
        del fields[draw(st.integers(0, len(fields) - 1))]
        lines[i] = sep.join(fields)
    elif kind == "add_field":
        lines[i] = sep.join([*fields, draw(st.sampled_from(["0", "1.5", "x"]))])
    elif kind == "duplicate":
        lines.insert(i, lines[i])
    elif kind == "swap" and len(data) > 1:
        j = draw(st.sampled_from([d for d in data if d != i]))
        lines[i], lines[j] = lines[j], lines[i]
    elif kind == "junk_line":
        lines.insert(i, draw(st.text(max_size=40)))
    return ("\n".join(lines) + "\n").encode("utf-8", "surrogatepass")


def _write(path, content: bytes) -> str:
    path = os.fspath(path)
    if path.endswith(".gz"):
        content = gzip.compress(content)
    with open(path, "wb") as f:
        f.write(content)
    return path


def _expect(read, path, check, names=None):
    """`read()` gives a result passing `check`, or a documented one-line error naming a file."""
    try:
        out = read()
    except ALLOWED as e:
        event(type(e).__name__)  # pytest --hypothesis-show-statistics shows the mix
        message = str(e)
        assert message and "\n" not in message, repr(message)
        wanted = [os.fspath(path)] if names is None else names
        assert any(n in message for n in wanted), (message, wanted)
        return None
    event("read")
    check(out)
    return out


def _increasing(t):
    t = np.asarray(t)
    assert t.ndim == 1 and np.all(np.isfinite(t)) and np.all(np.diff(t) > 0)


def _check_trajectory(traj: Trajectory):
    _increasing(traj.timestamps)
    n = traj.num_poses
    assert np.shape(traj.positions) == (n, 3) and np.all(np.isfinite(traj.positions))
    norms = np.linalg.norm(np.asarray(traj.quaternions), axis=1)
    assert np.shape(traj.quaternions) == (n, 4) and np.all(np.abs(norms - 1.0) <= 1e-3)


def _check_imu(imu: ImuData):
    _increasing(imu.timestamps)
    n = imu.num_samples
    for a in (imu.gyro, imu.accel):
        assert np.shape(a) == (n, 3) and np.all(np.isfinite(a))


# --------------------------------------------------------------------------- text tables

TUM = "# t x y z qx qy qz qw\n" + "".join(
    f"{t}.5 {t} 0.5 -1 0 0 0.6 0.8\n" for t in range(4)
)
IMU = "#timestamp [ns],wx,wy,wz,ax,ay,az\n" + "".join(
    f"{1_000_000_000 + 5_000_000 * k},0.1,0.2,0.3,0,0,9.81\n" for k in range(4)
)
GT8 = "".join(f"{1_000_000_000 + 5_000_000 * k},1,2,3,1,0,0,0\n" for k in range(3))
GT17 = "".join(
    f"{1_000_000_000 + 5_000_000 * k},1,2,3,0.5,0.5,0.5,0.5,0,0,0,0,0,0,0,0,0\n" for k in range(3)
)
POSES = "".join(f"1 0 0 {k} 0 1 0 0 0 0 1 {2 * k}\n" for k in range(3))
TIMES = "0.0\n0.1\n0.2\n"
OXTS = "Time dt accelX accelY accelZ omegaX omegaY omegaZ\n" + "".join(
    f"{100 + 0.01 * k} 0.01 0 0 9.8 0 0 0.1\n" for k in range(3)
)
GPS = "Time,X,Y,Z\n" + "".join(f"{100 + k},{k},0,0\n" for k in range(3))


@FUZZ
@given(content=mutated(TUM), gz=st.booleans(), keep_first=st.booleans())
def test_fuzz_tum(folder, content, gz, keep_first):
    path = _write(folder / ("t.txt.gz" if gz else "t.txt"), content)
    dup = "keep_first" if keep_first else "raise"
    _expect(lambda: tum.read_tum(path, duplicates=dup), path, _check_trajectory)


@FUZZ
@given(content=mutated(IMU, ","), gz=st.booleans())
def test_fuzz_euroc_imu_csv(folder, content, gz):
    path = _write(folder / ("imu.csv.gz" if gz else "imu.csv"), content)
    _expect(lambda: euroc.read_imu(path), path, _check_imu)


@FUZZ
@given(content=st.one_of(mutated(GT8, ","), mutated(GT17, ",")))
def test_fuzz_euroc_groundtruth_csv(folder, content):
    path = _write(folder / "gt.csv", content)

    def check(gt: GroundTruth):
        _check_trajectory(gt.trajectory)
        for field in gt[1:]:
            assert field is None or np.all(np.isfinite(field))

    _expect(lambda: euroc.read_groundtruth(path), path, check)


@FUZZ
@given(content=mutated(POSES), times=st.none() | mutated(TIMES))
def test_fuzz_kitti_poses_and_times(folder, content, times):
    path = _write(folder / "poses.txt", content)
    tpath = None if times is None else _write(folder / "times.txt", times)
    names = [path] if tpath is None else [path, tpath]
    _expect(lambda: kitti.read_poses(path, tpath), path, _check_trajectory, names)
    if tpath is not None:
        _expect(lambda: kitti.read_times(tpath), tpath, _increasing)


@FUZZ
@given(imu=mutated(OXTS), gps=mutated(GPS, ","))
def test_fuzz_kitti_oxts_imu_and_gps(folder, imu, gps):
    ipath = _write(folder / "KittiEquivBiasedImu.txt", imu)
    gpath = _write(folder / "KittiGps_converted.txt", gps)
    _expect(lambda: kitti.read_oxts_imu(ipath), ipath, _check_imu)

    def check_gps(out):
        _increasing(out[0])
        assert np.all(np.isfinite(out[1]))

    _expect(lambda: kitti.read_gps(gpath), gpath, check_gps)


@FUZZ
@given(
    content=st.one_of(mutated(IMU, ","), mutated(TUM), st.binary(max_size=200)),
    columns=st.sampled_from([1, 7, 8, (8, 17), (3, 4)]),
    delimiter=st.sampled_from([None, ","]),
    int_columns=st.sampled_from([(), (0,)]),
)
def test_fuzz_text_table(folder, content, columns, delimiter, int_columns):
    path = _write(folder / "table.txt", content)

    def check(table):
        allowed = (columns,) if isinstance(columns, int) else columns
        assert table.values.shape[1] in allowed and np.all(np.isfinite(table.values))
        assert table.integers.shape == (len(table.values), len(int_columns))

    read = lambda: read_table(path, columns=columns, delimiter=delimiter,  # noqa: E731
                              int_columns=int_columns)  # fmt: skip
    _expect(read, path, check)


# --------------------------------------------------------------------------- EuRoC folders


def _euroc(root) -> str:
    rng = np.random.default_rng(0)
    t = (1_000_000_000 + np.arange(3) * 50_000_000) / 1e9
    images = [rng.integers(0, 255, (6, 8), dtype=np.uint8) for _ in range(3)]
    cams = {
        c: CameraStream(c, "visible", PinholeCamera(10.0, 10.0, 4.0, 3.0), (8, 6),
                        se3.Pose(np.eye(3), np.zeros(3)), t,
                        LazyImages(lambda i: images[i], 3))
        for c in ("cam0", "cam1")
    }  # fmt: skip
    return euroc.write_sequence(Sequence("fuzz", cams, stereo_pairs={"v": ("cam0", "cam1")}), root)


@pytest.fixture(scope="module")
def euroc_root(folder):
    base = _euroc(folder / "euroc")
    with open(os.path.join(base, "cam0", "data.csv"), encoding="utf-8") as f:
        csv = f.read()
    with open(os.path.join(base, "cam0", "sensor.yaml"), encoding="utf-8") as f:
        yaml = f.read()
    return base, csv, yaml


@FUZZ
@given(data=st.data())
def test_fuzz_euroc_camera_csv(euroc_root, data):
    base, csv, _ = euroc_root
    content = data.draw(st.one_of(
        mutated(csv, ","),
        st.sampled_from(["../../../../etc/passwd", "/etc/passwd", "..", "a/../../b.png", " "])
        .map(lambda name: csv.replace("1000050000.png", name).encode()),
    ))  # fmt: skip
    path = _write(os.path.join(base, "cam0", "data.csv"), content)

    def check(seq):
        cam = seq.cameras["cam0"]
        _increasing(cam.timestamps)
        for i in range(len(cam.images)):
            assert cam.images[i].shape == (6, 8)

    names = [path, os.path.join(base, "cam1", "data.csv")]
    _expect(lambda: euroc.read_sequence(base), path, check, names)


@FUZZ
@given(data=st.data())
def test_fuzz_euroc_sensor_yaml(euroc_root, data):
    base, _, yaml = euroc_root
    content = data.draw(mutated(yaml, None))
    path = _write(os.path.join(base, "cam1", "sensor.yaml"), content)

    def check(info: euroc.CameraInfo):
        assert np.all(np.isfinite(np.asarray(info.camera))) and info.camera.fx > 0
        assert min(info.resolution) >= 1 and np.all(np.isfinite(info.distortion))

    _expect(lambda: euroc.read_camera_yaml(path), path, check)


# --------------------------------------------------------------------------- image folders


def _png(shape, dtype) -> bytes:
    ok, buf = cv2.imencode(".png", np.full(shape, 7, dtype))
    assert ok
    return buf.tobytes()


IMAGE_BYTES = st.one_of(
    st.binary(max_size=200),
    st.integers(0, 60).map(lambda k: _png((6, 8), np.uint8)[:k]),  # truncated PNG
    st.sampled_from([_png((6, 8), np.uint8), _png((7, 8), np.uint8), _png((6, 8), np.uint16),
                     _png((6, 8, 3), np.uint8)]),
)  # fmt: skip


@FUZZ
@given(which=st.sampled_from(["visual/0001v.png", "thermal/0001i.png", "visual/0002v.png"]),
       content=IMAGE_BYTES)  # fmt: skip
def test_fuzz_tno_images(folder, which, content):
    root = folder / "tno"
    for sub, suffix in (("visual", "v"), ("thermal", "i")):
        (root / sub).mkdir(parents=True, exist_ok=True)
        for k in (1, 2, 3):
            (root / sub / f"{k:04d}{suffix}.png").write_bytes(_png((6, 8), np.uint8))
    path = _write(root / which, content)

    def check(seq):
        for cam in seq.cameras.values():
            for i in range(len(cam.images)):
                assert cam.images[i].shape == cam.images[0].shape

    try:
        seq = tno.read_pairs(root)
    except ALLOWED as e:
        assert os.fspath(root) in str(e) and "\n" not in str(e)
        return
    # The message may name another frame: the one that differs from an odd frame 0.
    _expect(lambda: check(seq), path, lambda _: None, [os.fspath(root)])


# --------------------------------------------------------------------------- MS2 calib.npy

MS2_SEQ = "seq"


def _ms2_calib():
    k = np.array([[10.0, 0, 4], [0, 10.0, 3], [0, 0, 1]])
    calib = {f"K_{m}{s}": k for m in ("rgb", "thr") for s in "LR"}
    for key in ("rgbR", "thrR", "nir2rgb", "nir2thr", "nir2imu"):
        calib[f"R_{key}"] = np.eye(3)
        calib[f"T_{key}"] = np.array([[-300.0], [0.0], [0.0]])
    return calib


@pytest.fixture(scope="module")
def ms2_root(folder):
    root = folder / "ms2"
    sync = root / "sync_data" / MS2_SEQ
    for key in ("rgb", "thr"):
        for side in ("left", "right"):
            (sync / key / f"img_{side}").mkdir(parents=True)
            for i in range(2):
                (sync / key / f"img_{side}" / f"{i:06d}.png").write_bytes(_png((6, 8), np.uint8))
    return root


def _npy_bytes(obj) -> bytes:
    buf = io.BytesIO()
    np.save(buf, obj, allow_pickle=True)
    return buf.getvalue()


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo fuzz-pwned > /dev/null",))


BAD_VALUES = st.sampled_from([
    np.full((3, 3), np.nan), np.full((3, 3), 1e308), "abc", None, ["a", "b"], {"x": 1},
    np.zeros((2, 2)), 2 * np.eye(3), np.eye(3)[None], _Evil(), np.array(["x"] * 9),
])  # fmt: skip


@st.composite
def calib_bytes(draw) -> bytes:
    valid = _npy_bytes(_ms2_calib())
    kind = draw(st.sampled_from(["valid", "bytes", "truncate", "flip", "value", "drop", "plain",
                                 "list"]))  # fmt: skip
    if kind == "bytes":
        return draw(st.binary(max_size=300))
    if kind == "truncate":
        return valid[: draw(st.integers(0, len(valid)))]
    if kind == "flip":
        raw = bytearray(valid)
        for _ in range(draw(st.integers(1, 4))):
            raw[draw(st.integers(0, len(raw) - 1))] = draw(st.integers(0, 255))
        return bytes(raw)
    if kind == "plain":
        return _npy_bytes(np.eye(3))  # a numeric array, no dict
    if kind == "list":
        return _npy_bytes(np.array([1, "a", None], dtype=object))
    calib = _ms2_calib()
    key = draw(st.sampled_from(sorted(calib)))
    if kind == "drop":
        del calib[key]
    elif kind == "value":
        calib[key] = draw(BAD_VALUES)
    return _npy_bytes(calib)


@FUZZ
@given(content=calib_bytes())
def test_fuzz_ms2_calib(ms2_root, content):
    path = _write(ms2_root / "sync_data" / MS2_SEQ / "calib.npy", content)

    def check(seq):
        for cam in seq.cameras.values():
            assert np.all(np.isfinite(np.asarray(cam.camera)))
            assert np.all(np.isfinite(np.asarray(cam.body_from_camera.rotation)))

    _expect(lambda: ms2.read_sequence(ms2_root, MS2_SEQ), path, check)


def test_pickle_refusal_is_by_name_not_by_luck(ms2_root):
    # The evil value of the fuzz strategy in isolation: refused by find_class, never called.
    calib = _ms2_calib()
    calib["K_rgbL"] = _Evil()
    path = _write(ms2_root / "sync_data" / MS2_SEQ / "calib.npy", _npy_bytes(calib))
    with pytest.raises(InputError, match=r"refusing to load posix\.system"):
        ms2.read_sequence(ms2_root, MS2_SEQ)
    assert pickle.dumps(_Evil())  # the payload itself is a valid pickle
    assert os.path.isfile(path)
