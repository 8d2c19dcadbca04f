"""The two retinal scales (SPEC §4)."""

import numpy as np

from aec_dist.sim.retina import retina_frame


def test_fine_is_the_centre_and_coarse_the_rounded_3x3_mean():
    rng = np.random.default_rng(0)
    left, right = (rng.integers(0, 256, (96, 96, 3), dtype=np.uint8) for _ in range(2))
    frame = retina_frame(left, right)
    assert frame.shape == (2, 2, 3, 32, 32) and frame.dtype == np.uint8
    for eye, image in enumerate((left, right)):
        np.testing.assert_array_equal(frame[0, eye], image[32:64, 32:64].transpose(2, 0, 1))
        blocks = image.astype(np.int64).reshape(32, 3, 32, 3, 3).sum(axis=(1, 3))
        np.testing.assert_array_equal(frame[1, eye], ((blocks + 4) // 9).transpose(2, 0, 1))
