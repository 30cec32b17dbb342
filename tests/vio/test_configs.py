"""Tests of `msjax.vio.configs`: camera configurations as objects."""

import dataclasses
import types

import pytest

from msjax.errors import InputError
from msjax.vio import configs, params


def _seq(*pairs):
    cams = {"visible": ("cam0", "cam1"), "thermal": ("cam2", "cam3"),
            "multispectral": ("cam0", "cam2")}  # fmt: skip
    return types.SimpleNamespace(name="s", stereo_pairs={p: cams[p] for p in pairs})


def test_the_thesis_configurations_in_table_order():
    assert tuple(configs.CONFIGS) == ("visible", "thermal", "multispectral", "fourway", "union")
    assert configs.MODALITIES == ("visible", "thermal", "multispectral", "fourway")
    assert params.MODALITIES == configs.MODALITIES
    assert configs.get("fourway") is configs.FOURWAY and configs.get(configs.UNION) is configs.UNION
    with pytest.raises(InputError, match="unknown configuration 'stereo'; valid: visible, "):
        configs.get("stereo")


def test_union_is_a_composition_of_two_configurations():
    u = configs.UNION
    assert u.slots == (configs.VISIBLE, configs.THERMAL)
    assert configs.VISIBLE.slots == (configs.VISIBLE,)
    assert u.pairs == ("visible", "thermal") and u.frontend is None
    assert [p.modality for p in u.slots] == ["visible", "thermal"]
    with pytest.raises(ValueError, match="composition"):
        u.modality  # noqa: B018
    # Any two measuring configurations compose; compositions do not nest.
    mixed = configs.union(configs.THERMAL, configs.MULTISPECTRAL, name="mixed")
    assert mixed.pairs == ("thermal", "multispectral") and mixed.reference_pair == "thermal"
    with pytest.raises(ValueError, match="two or more"):
        configs.union(configs.UNION, configs.VISIBLE)
    with pytest.raises(dataclasses.FrozenInstanceError):
        u.name = "other"  # type: ignore[misc]


def test_what_a_sequence_supports_and_its_reference_camera():
    euroc_like = _seq("visible")
    assert [c.name for c in configs.available(euroc_like)] == ["visible"]
    full = _seq("visible", "thermal", "multispectral")
    assert [c.name for c in configs.available(full)] == list(configs.CONFIGS)
    assert configs.FOURWAY.reference_camera(full) == "cam0"
    assert configs.UNION.reference_camera(full) == "cam0"
    assert configs.THERMAL.reference_camera(full) == "cam2"
    assert configs.MULTISPECTRAL.reference_camera(full) == "cam0"
    with pytest.raises(ValueError, match="has no 'thermal' stereo pair"):
        configs.THERMAL.reference_camera(euroc_like)
