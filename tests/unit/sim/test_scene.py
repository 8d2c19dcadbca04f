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
        for _ in range(2 * RECONNECT_EVERY_TEXTURES):  # two reconnects
            scene.set_texture(texture)
        grown = _resident_mb() - settled
        # without the reconnects, the 32 loads held ~300 MB more (measured)
        assert grown < 40, f"resident memory grew by {grown:.0f} MB over {2 * RECONNECT_EVERY_TEXTURES} texture loads"
        scene.set_screen(0.0, 0.0)
        left, right = scene.render(HeadState(vergence=fixation_vergence_px(2.0)), 2.0)
        assert left.shape == right.shape == (96, 96, 3) and left.std() > 0  # still draws the texture
    finally:
        scene.close()


def test_a_named_texture_shown_again_is_not_loaded_again_and_looks_the_same():
    """The test's stimuli come back often (20 in turn): a key the client holds is reused,
    and after the reconnect the same key is loaded afresh, drawing the same pixels."""
    scene = Scene(50.0)
    rng = np.random.default_rng(1)
    textures = [rng.integers(0, 256, (256, 256, 3), dtype=np.uint8) for _ in range(3)]
    head = HeadState(vergence=fixation_vergence_px(2.0))
    try:
        scene.set_screen(0.0, 0.0)
        first = []
        for k, texture in enumerate(textures):
            scene.set_texture(texture, key=("test", k))
            first.append(scene.render(head, 2.0))
        loads = scene._loads
        for k in (0, 2, 1, 0):
            scene.set_texture(textures[k], key=("test", k))
            assert all(np.array_equal(a, b) for a, b in zip(scene.render(head, 2.0), first[k])), k
        assert scene._loads == loads  # shown again, not loaded again
        scene.set_texture(textures[0])  # an unnamed texture is always loaded
        assert scene._loads == loads + 1
        while scene._loads < RECONNECT_EVERY_TEXTURES:
            scene.set_texture(textures[0])
        scene.set_texture(textures[0])  # this load reconnects first: the client's textures are gone
        scene.set_texture(textures[1], key=("test", 1))
        assert scene._loads == RECONNECT_EVERY_TEXTURES + 2  # so the named one is loaded afresh
        scene.set_screen(0.0, 0.0)  # (a new client's screen is where it was built, as after any reconnect)
        assert all(np.array_equal(a, b) for a, b in zip(scene.render(head, 2.0), first[1]))
    finally:
        scene.close()
