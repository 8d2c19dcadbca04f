"""Two scales per eye (SPEC §4) and the parvo/magno input stacks (SPEC §5).

A retina frame is uint8 of shape (2 scales, 2 eyes, 3, 32, 32): scale 0 = fine (the
central 32x32 px, 9 degrees), scale 1 = coarse (all 96x96 px, 27 degrees, 3x3 area
average); eye 0 = left.
"""

from __future__ import annotations

import cv2
import numpy as np

SCALES = ("fine", "coarse")
SIDE = 32


def retina_frame(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    frame = np.empty((2, 2, 3, SIDE, SIDE), dtype=np.uint8)
    for eye, image in enumerate((left, right)):
        frame[0, eye] = image[SIDE:2 * SIDE, SIDE:2 * SIDE].transpose(2, 0, 1)
        # INTER_AREA at an integer factor: the rounded mean of each 3x3 block, ~10x faster
        # than the numpy reduction (tests/sim/test_retina.py checks it against one).
        frame[1, eye] = cv2.resize(image, (SIDE, SIDE), interpolation=cv2.INTER_AREA).transpose(2, 0, 1)
    return frame


def magno_stack(previous: np.ndarray, current: np.ndarray) -> np.ndarray:
    """(2 scales, 12, 32, 32) uint8: [L_t-1, R_t-1, L_t, R_t] on the channel axis."""
    return np.concatenate([previous.reshape(2, 6, SIDE, SIDE), current.reshape(2, 6, SIDE, SIDE)], axis=1)


def parvo_of_magno(magno: np.ndarray) -> np.ndarray:
    """The parvo stack [L_t, R_t] is the second half of the magno stack's channels."""
    return magno[..., 6:, :, :]
