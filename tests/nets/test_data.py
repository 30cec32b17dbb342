"""Tests of msjax.nets.data: synthetic frame pairs, labels, cache, splits, batches, TNO pairs."""

import cv2
import jax
import numpy as np
import pytest

from msjax import files
from msjax.data import synthetic
from msjax.data import trajectories as trj
from msjax.geometry import quaternion, se3, so3
from msjax.nets import data

NAME = "traj1-none-empty"
# The contract's default data set (2 s at 20 fps, 96x72): shared with the other nets tests
# through the on-disk cache, so the suite renders it once.
W, H = 96, 72


@pytest.fixture(scope="module")
def default_pairs() -> data.Pairs:
    return data.pairs([NAME])


def test_shapes_dtypes_and_ranges(default_pairs):
    p = default_pairs
    n = 39  # 2 s at 20 fps = 40 frames = 39 consecutive pairs
    assert p.num_pairs == n
    for f in ("visible", "thermal", "flow_visible", "flow_thermal"):
        assert getattr(p, f).shape == (n, 2, H, W) and getattr(p, f).dtype == np.float32, f
    for f in ("flow_valid_visible", "flow_valid_thermal", "edges_visible", "edges_thermal",
              "keypoints_visible", "keypoints_thermal"):  # fmt: skip
        assert getattr(p, f).shape == (n, H, W) and getattr(p, f).dtype == np.bool_, f
    assert p.imu.shape == (n, 10, 6) and p.pose.shape == (n, 6)  # 200 Hz / 20 fps = 10
    for f in ("visible", "thermal"):
        x = getattr(p, f)
        assert x.min() >= 0.0 and x.max() <= 1.0 and x.std() > 0.02, f  # images, not blank
    # Pair k's second frame is pair k+1's first.
    np.testing.assert_array_equal(p.visible[:-1, 1], p.visible[1:, 0])
    np.testing.assert_array_equal(p.thermal[:-1, 1], p.thermal[1:, 0])
    # Labels present in both modalities, and most flow valid in a room seen from inside.
    for mod in ("visible", "thermal"):
        assert getattr(p, f"edges_{mod}").any(axis=(1, 2)).all()
        assert getattr(p, f"keypoints_{mod}").any(axis=(1, 2)).all()
        assert getattr(p, f"flow_valid_{mod}").mean() > 0.8


def test_pose_and_imu_targets_match_the_world(default_pairs):
    # Independent reference: the preset trajectory evaluated at the frame times directly.
    p = default_pairs
    t = np.arange(p.num_pairs + 1) / 20.0
    kin = trj.kinematics("traj1", t)
    body = se3.Pose(quaternion.to_matrix(kin.quaternions), kin.positions)
    a = se3.Pose(body.rotation[:-1], body.translation[:-1])
    b = se3.Pose(body.rotation[1:], body.translation[1:])
    rel = se3.compose(se3.inverse(a), b)
    # float32 storage of values <= 0.05: absolute rounding below 1e-8; 1e-7 leaves headroom.
    np.testing.assert_allclose(p.pose[:, :3], np.asarray(rel.translation), atol=1e-7)
    np.testing.assert_allclose(p.pose[:, 3:], np.asarray(so3.log(rel.rotation)), atol=1e-7)
    assert np.abs(p.pose[:, :3]).max() > 1e-3  # the robot moves: the targets are not zero
    seq = synthetic.sequence(NAME, duration=2.0, resolution=(W, H))
    gyro, accel = np.asarray(seq.imu.gyro), np.asarray(seq.imu.accel)
    # Pair k holds IMU rows 10k .. 10k+9 (frames on every 10th sample), float32-rounded
    # (relative 6e-8 of |accel| <= 11 m/s^2: 1e-6 absolute).
    rows = 10 * np.arange(p.num_pairs)[:, None] + np.arange(10)[None, :]
    np.testing.assert_allclose(p.imu[..., :3], gyro[rows], atol=1e-6)
    np.testing.assert_allclose(p.imu[..., 3:], accel[rows], atol=1e-6)


def _warp_error(img0, img1, flow, valid):
    """Mean |I1(x + f(x)) - I0(x)| over valid pixels, and the same without the flow."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    warped = cv2.remap(img1, u + flow[0], v + flow[1], cv2.INTER_LINEAR)
    return np.abs(warped - img0)[valid].mean(), np.abs(img1 - img0)[valid].mean()


def test_visible_flow_aligns_the_next_frame(default_pairs):
    p = default_pairs
    errs = np.array([
        _warp_error(p.visible[k, 0], p.visible[k, 1], p.flow_visible[k], p.flow_valid_visible[k])
        for k in range(p.num_pairs)
    ])  # fmt: skip
    # Measured: warping removes about a third of the frame difference (0.035 vs 0.054; the
    # rest is sensor noise that does not move with the scene). A flow scaled wrongly by 0.5 /
    # 2 per axis leaves 0.045, above the 0.8 bound, so the bound catches scale errors.
    assert errs[:, 0].mean() < 0.8 * errs[:, 1].mean()


def test_thermal_labels_are_resized_consistently():
    # A linear flow field is reproduced exactly by bilinear upsampling (pixel centres aligned),
    # so the resized flow must equal the scaled field at the mapped coordinates.
    tw, th = 48, 36
    u, v = np.meshgrid(np.arange(tw, dtype=np.float32), np.arange(th, dtype=np.float32))
    flow = np.stack([0.5 + 0.02 * u, -0.3 + 0.01 * v], -1).astype(np.float32)
    valid = np.ones((th, tw), bool)
    valid[10, 20] = False
    edges = np.zeros((th, tw), bool)
    edges[5, 7] = True
    kps = np.array([[7.2, 5.1], [40.25, 30.6]], np.float32)
    lab = synthetic.FrameLabels(None, None, flow, valid, None, edges, kps, None)  # type: ignore
    f2, v2, e2, k2 = data._thermal_labels(lab, (W, H))
    sx, sy = W / tw, H / th
    uu, vv = np.meshgrid(np.arange(W), np.arange(H))
    ut, vt = (uu + 0.5) / sx - 0.5, (vv + 0.5) / sy - 0.5
    inner = (ut >= 0) & (ut <= tw - 1) & (vt >= 0) & (vt <= th - 1)  # no border clamping
    # float32 interpolation of values ~2: 1e-5 absolute.
    np.testing.assert_allclose(f2[..., 0][inner], (sx * (0.5 + 0.02 * ut))[inner], atol=1e-5)
    np.testing.assert_allclose(f2[..., 1][inner], (sy * (-0.3 + 0.01 * vt))[inner], atol=1e-5)
    # The invalid thermal pixel invalidates exactly the target pixels that interpolate it.
    touches = (np.abs(ut - 20) < 1) & (np.abs(vt - 10) < 1)
    np.testing.assert_array_equal(~v2, touches)
    assert e2[5 * 2 : 5 * 2 + 2, 7 * 2 : 7 * 2 + 2].all() and e2.sum() == 4  # 2x nearest
    assert k2[11, 15] and k2[62, 81] and k2.sum() == 2  # (u + 0.5) * 2 - 0.5, rounded


def test_cache_is_bit_exact_and_used(tmp_path, monkeypatch, default_pairs):
    # The cache mechanics on a stand-in for the (slow, compile-bound) render: the real build
    # is covered by `default_pairs` above. The stand-in returns 5 frames / 4 pairs of the
    # default pairs' arrays, so dtypes and shapes are those of a real build.
    monkeypatch.setenv("MSJAX_CACHE", str(tmp_path))
    builds = []

    def fake_build(name, seed, duration, resolution, cache):
        builds.append((name, seed))
        p = default_pairs
        frames = {f: np.concatenate([getattr(p, f)[:4, 0], getattr(p, f)[3:4, 1]])
                  for f in ("visible", "thermal")}  # fmt: skip
        out = {f: np.round(x * 255).astype(np.uint8) for f, x in frames.items()}
        out.update({f: getattr(p, f)[:4] for f in p._fields if f not in out})
        out["pose"] = out["pose"] + np.float32(seed)
        return out

    monkeypatch.setattr(data, "_build", fake_build)
    first = data.pairs([NAME])
    assert builds == [(NAME, 0)] and first.num_pairs == 4
    assert len(list((tmp_path / "nets").glob("*.npz"))) == 1
    warm = data.pairs([NAME])
    assert len(builds) == 1  # read from the cache
    for x, y in zip(first, warm, strict=True):
        assert x.dtype == y.dtype
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(warm.visible, default_pairs.visible[:4])  # uint8 roundtrip
    # stride selects pairs 0, 2; two sequences concatenate in order.
    np.testing.assert_array_equal(data.pairs([NAME], stride=2).pose, warm.pose[::2])
    twice = data.pairs([NAME, NAME])
    np.testing.assert_array_equal(twice.visible, np.concatenate([warm.visible, warm.visible]))
    assert len(builds) == 1
    other = data.pairs([NAME], seed=1)  # another key: built again, not served from seed 0
    assert len(builds) == 2
    np.testing.assert_array_equal(other.pose, warm.pose + 1)
    data.pairs([NAME], cache=False)
    assert len(builds) == 3 and len(list((tmp_path / "nets").glob("*.npz"))) == 2
    for path in (tmp_path / "nets").glob("*.npz"):
        path.write_bytes(b"not an npz")
    # A corrupt entry is reported once, deleted and rebuilt (never an error on every later run).
    with pytest.warns(files.CacheWarning, match="corrupt cache entry"):
        data.pairs([NAME])
    assert len(builds) == 4
    data.pairs([NAME])  # the rebuilt entry is served
    assert len(builds) == 4
    monkeypatch.setenv("MSJAX_CACHE", "off")
    data.pairs([NAME])
    assert len(builds) == 5


def test_bad_arguments():
    with pytest.raises(ValueError, match="unknown synthetic sequence"):
        data.pairs(["traj9-none-empty"])
    with pytest.raises(ValueError, match="names must be a sequence"):
        data.pairs(NAME)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="at least one"):
        data.pairs([])
    with pytest.raises(ValueError, match="stride"):
        data.pairs([NAME], stride=0)
    with pytest.raises(ValueError, match="resolution"):
        data.pairs([NAME], resolution=(4, 4))


def test_split_batches_and_random_pairs(key):
    p = data.random_pairs(10, key=key, resolution=(16, 12), m=3)
    assert p.visible.shape == (10, 2, 12, 16) and p.imu.shape == (10, 3, 6)
    assert p.visible.dtype == np.float32 and p.edges_visible.dtype == np.bool_
    p = p._replace(pose=np.arange(10, dtype=np.float32)[:, None] * np.ones(6, np.float32))
    a, b = data.split(p, 0.8)
    assert a.num_pairs == 8 and b.num_pairs == 2
    np.testing.assert_array_equal(np.concatenate([a.pose, b.pose])[:, 0], np.arange(10))
    with pytest.raises(ValueError, match="fraction"):
        data.split(p, 1.0)
    with pytest.raises(ValueError, match="empty part"):
        data.split(p, 0.01)
    it = data.batches(p, 3, key=key)
    seen = [next(it).pose[:, 0] for _ in range(6)]  # two epochs of 3 batches (one dropped)
    for epoch in (seen[:3], seen[3:]):
        ids = np.concatenate(epoch)
        assert len(set(ids.tolist())) == 9  # no pair twice within an epoch
    assert not np.array_equal(np.concatenate(seen[:3]), np.concatenate(seen[3:]))  # reshuffled
    with pytest.raises(ValueError, match="batch_size"):
        next(data.batches(p, 11, key=key))
    # Deterministic in the key.
    again = data.batches(p, 3, key=key)
    np.testing.assert_array_equal(next(again).pose, seen[0][:, None] * np.ones(6))
    assert isinstance(next(data.batches(p, 2, key=jax.random.key(1))).pose, np.ndarray)


def test_tno_pairs(shared_data):
    vis, lwir = data.tno_pairs(shared_data / "tno_vis_lwir", resolution=(64, 48))
    assert vis.shape == lwir.shape == (32, 48, 64)  # 32 registered pairs
    assert vis.dtype == lwir.dtype == np.float32
    for x in (vis, lwir):
        assert x.min() >= 0.0 and x.max() <= 1.0 and x.std() > 0.05
    assert not np.allclose(vis, lwir, atol=0.05)  # two different modalities


def test_downsample(default_pairs):
    p = default_pairs
    q = data.downsample(p, 2)
    assert q.visible.shape == (39, 2, 36, 48) and q.flow_valid_thermal.shape == (39, 36, 48)
    assert q.visible.dtype == np.float32 and q.edges_visible.dtype == np.bool_
    # Block (i, j) of pair 3 against a direct computation; float32 means of 4 values: 1e-6.
    i, j = 7, 11
    blk = (slice(2 * i, 2 * i + 2), slice(2 * j, 2 * j + 2))
    np.testing.assert_allclose(q.thermal[3, 1, i, j], p.thermal[3, 1][blk].mean(), atol=1e-6)
    np.testing.assert_allclose(q.flow_visible[3, :, i, j],
                               p.flow_visible[3][:, blk[0], blk[1]].mean(axis=(1, 2)) / 2,
                               atol=1e-6)  # fmt: skip
    assert q.flow_valid_visible[3, i, j] == p.flow_valid_visible[3][blk].all()
    # Labels survive: a block holds an edge iff one of its pixels does.
    np.testing.assert_array_equal(q.edges_visible.sum(axis=(1, 2)) > 0,
                                  p.edges_visible.sum(axis=(1, 2)) > 0)  # fmt: skip
    assert q.edges_visible.mean() >= p.edges_visible.mean()
    assert q.keypoints_thermal.sum() <= p.keypoints_thermal.sum()
    np.testing.assert_array_equal(q.pose, p.pose)
    with pytest.raises(ValueError, match="factor"):
        data.downsample(p, 5)
