"""The pybullet scene over a long run (real pybullet)."""

import numpy as np

from aec_dist.sim.head import HeadState, fixation_vergence_px
from aec_dist.sim.scene import RECONNECT_EVERY_TEXTURES, Scene


def _resident_mb() -> float:
    return int(open("/proc/self/statm").read().split()[1]) * 4096 / 1e6


def test_texture_loads_do_not_accumulate_memory():
    """pybullet frees loaded textures only when its client disconnects (~5 MB each
    otherwise: a worker grew by ~1 MB per episode before the scene reconnected)."""
    scene = Scene(50.0)
    texture = np.random.default_rng(0).integers(0, 256, (1024, 1024, 3), dtype=np.uint8)
    try:
        for _ in range(RECONNECT_EVERY_TEXTURES):
            scene.set_texture(texture)
        settled = _resident_mb()
        for _ in range(3 * RECONNECT_EVERY_TEXTURES):
            scene.set_texture(texture)
        grown = _resident_mb() - settled
        # 48 more loads would hold ~230 MB if textures were kept
        assert grown < 40, f"resident memory grew by {grown:.0f} MB over {3 * RECONNECT_EVERY_TEXTURES} texture loads"
        scene.set_screen(0.0, 0.0)
        left, right = scene.render(HeadState(vergence=fixation_vergence_px(2.0)), 2.0)
        assert left.shape == right.shape == (96, 96, 3) and left.std() > 0  # still draws the texture
    finally:
        scene.close()

