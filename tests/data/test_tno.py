"""TNO visible/LWIR pairs: counts, shapes, nominal camera."""

import numpy as np
import pytest

from msjax.data._text import DataFormatError
from msjax.data.tno import read_pairs


def test_real_tno(shared_data):
    seq = read_pairs(shared_data / "tno_vis_lwir")
    assert set(seq.cameras) == {"visible", "thermal"}
    for cam in seq.cameras.values():
        assert len(cam.images) == 32 and cam.resolution == (360, 270)
        img = cam.images[31]
        assert img.shape == (270, 360) and img.dtype == np.uint8
        np.testing.assert_array_equal(cam.timestamps, np.arange(32.0))
        assert tuple(cam.camera) == (360.0, 360.0, 180.0, 135.0)
    assert seq.metadata["nominal_camera"] is True
    assert seq.cameras["thermal"].modality == "thermal"


def test_unpaired_frames(tmp_path):
    import cv2

    (tmp_path / "visual").mkdir()
    (tmp_path / "thermal").mkdir()
    img = np.zeros((4, 6), np.uint8)
    cv2.imwrite(str(tmp_path / "visual" / "1v.png"), img)
    cv2.imwrite(str(tmp_path / "thermal" / "2i.png"), img)
    with pytest.raises(DataFormatError, match="without a partner"):
        read_pairs(tmp_path)
