"""Tests of msjax.vio.params: construction and validation, the file round trip, the presets."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msjax.filters import eskf, imu
from msjax.nets import checkpoint
from msjax.vio import params as vp


def _leaves(p):
    return [np.asarray(x) for x in jax.tree.leaves(p)]


def test_make_builds_every_leaf_and_replace_converts():
    p = vp.make(imu.ADIS16448, (1e-3, 0.05, 1e-3, 0.1, 0.1, 0.0),
                vo_variance_scale={"thermal": 4.0}, gate_probability=0.99)  # fmt: skip
    np.testing.assert_allclose(np.asarray(p.vo_variance_scale()), [1.0, 4.0, 1.0, 1.0])
    np.testing.assert_allclose(np.asarray(p.initial_sigma()), [1e-3, 0.05, 1e-3, 0.1, 0.1, 0.0])
    # Positives are stored as logs (a known state, sigma 0, as -inf); a dict changes only the
    # modalities it names.
    assert np.asarray(p.log_initial_sigma)[5] == -np.inf
    q = p.replace(vo_variance_scale={"visible": 2.0})
    np.testing.assert_allclose(np.asarray(q.vo_variance_scale()), [2.0, 4.0, 1.0, 1.0])
    assert float(p.vo_scale("thermal")) == 4.0 and float(p.gate_probability) == 0.99
    np.testing.assert_allclose([float(x) for x in p.noise()], list(imu.ADIS16448), rtol=1e-12)
    # imu_noise takes densities (ImuNoise) or logs (NoiseParams, what tuning.fit returns).
    logs = eskf.NoiseParams(*(jnp.log(jnp.asarray(x)) + 1.0 for x in imu.ADIS16448))
    q = p.replace(imu_noise=logs)
    np.testing.assert_allclose([float(x) for x in q.noise()],
                               np.e * np.asarray(imu.ADIS16448), rtol=1e-12)  # fmt: skip
    np.testing.assert_allclose(_leaves(p.replace(imu_noise=imu.ADIS16448))[:4], _leaves(p)[:4])
    d = p.as_dict()
    assert d["vo_variance_scale"]["thermal"] == 4.0 and d["gate_probability"] == 0.99
    assert d["imu_noise"]["gyro_noise_density"] == pytest.approx(imu.ADIS16448.gyro_noise_density)


@pytest.mark.parametrize(
    "change, words",
    [
        ({"initial_sigma": np.ones(5)}, "log_initial_sigma must have shape (6,)"),
        ({"initial_sigma": -np.ones(6)}, "initial_sigma must be finite and >= 0"),
        ({"log_initial_sigma": np.full(6, np.inf)}, "initial sigmas must be finite"),
        ({"vo_variance_scale": np.zeros(4)}, "vo_variance_scale must be finite and > 0"),
        ({"log_vo_variance_scale": np.full(4, -np.inf)}, "VO variance scales must be finite"),
        ({"gate_probability": 1.0}, "gate_probability must be in (0, 1)"),
    ],
)
def test_values_out_of_range_are_refused(change, words, unchecked):
    p = vp.make(imu.MTI_G_710, (0.1,) * 6)
    # The wrong shape breaks the annotation: the test checks the library's own message.
    match = words.replace("(", r"\(").replace(")", r"\)")
    with unchecked(), pytest.raises(ValueError, match=match):
        p.replace(**change)
    with pytest.raises(ValueError, match="unknown modalities"):
        vp.make(imu.MTI_G_710, (0.1,) * 6, vo_variance_scale={"infrared": 2.0})
    with pytest.raises(ValueError, match="modality must be one of"):
        p.vo_scale("union")


def test_traced_params_pass_through_jit_and_grad():
    # Inside jit / grad the values are tracers: construction must not inspect them.
    p = vp.make(imu.MTI_G_710, (0.1,) * 6)

    def f(log_scale):
        q = dataclasses.replace(p, log_vo_variance_scale=log_scale)
        return jnp.sum(q.vo_variance_scale())

    np.testing.assert_allclose(jax.jit(jax.grad(f))(jnp.zeros(4)), np.ones(4))


def test_save_load_round_trip_and_bad_files(tmp_path):
    p = vp.make(imu.ADIS16448, (1e-3, 0.05, 1e-3, 0.1, 0.1, 0.0),
                vo_variance_scale=(1.0, 2.0, 3.0, 4.0), gate_probability=0.995)  # fmt: skip
    path = vp.save(tmp_path / "p.eqx", p)
    q = vp.load(path)
    assert isinstance(q, vp.VioParams)
    for a, b in zip(_leaves(p), _leaves(q), strict=True):
        np.testing.assert_array_equal(a, b)  # bit-identical
    assert checkpoint.load(path, vp._like(), None, None).meta["values"] == p.as_dict()
    (tmp_path / "junk.eqx").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not an msjax checkpoint"):
        vp.load(tmp_path / "junk.eqx")
    # A network checkpoint is not a parameter file: refused by its model key.
    checkpoint.save(tmp_path / "net.eqx", {"w": jnp.ones(3)}, None, None, 0, name="deepvio")
    with pytest.raises(ValueError, match="saved for model 'deepvio'"):
        vp.load(tmp_path / "net.eqx")
    with pytest.raises(TypeError, match="VioParams"):
        vp.save(tmp_path / "x.eqx", {"not": "params"})  # type: ignore[arg-type]


class _Seq:
    def __init__(self, source):
        self.name, self.metadata = "s", {"source": source}


def test_presets_by_data_source_and_a_source_without_one():
    syn = vp.VioParams.default(_Seq("msjax.data.synthetic"))
    np.testing.assert_allclose([float(x) for x in syn.noise()], list(imu.MTI_G_710), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(syn.initial_sigma()),
                               vp.PRESETS["msjax.data.synthetic"].initial_sigma)  # fmt: skip
    assert float(syn.gate_probability) == vp.GATE_PROBABILITY
    euroc = vp.for_sequence(_Seq("euroc"))
    np.testing.assert_allclose([float(x) for x in euroc.noise()], list(imu.ADIS16448))
    with pytest.raises(ValueError, match=r"'ms2' has no IMU noise preset.*params="):
        vp.for_sequence(_Seq("ms2"))
