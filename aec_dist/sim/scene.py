"""The pybullet scene: a textured screen and the head's two eye cameras (DIRECT, TinyRenderer).

Geometry (world frame: x right, y forward, z up, head centre at the origin). Pan turns
the head about z, tilt about its own x axis; each eye turns about the head's z axis by
half the vergence, inward. The screen is a flat square facing the head centre.

Constant texture footprint: the screen is drawn at a fixed radius R0 and the eyes'
baseline is scaled by R0/d. That is the true scene (eyes 6.8 cm apart, screen at d m)
scaled uniformly about the head centre, which leaves every image unchanged, so one
prefiltered texture resolution fits every distance and a far screen cannot alias.
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import sys
import tempfile

import cv2
import numpy as np


@contextlib.contextmanager
def _quiet():
    """pybullet writes its build time to stderr on import and on connect: keep it out
    of every worker's log (only during those calls)."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


with _quiet():
    import pybullet

from aec_dist.sim.head import INTEROCULAR_M, PX_DEG, HeadState, px_to_rad  # noqa: E402 - after the quiet pybullet import above
from aec_dist.sim.perturb import NOMINAL, Perturbation  # noqa: E402

RENDER_PX = 96
"""Rendered side of each eye's image: the central 96x96 px of the 320x240 eye camera."""
RENDER_RADIUS_M = 1.0
"""Radius of the screen in render space (see the module docstring)."""
RENDER_FOV_DEG = math.degrees(2 * math.atan(RENDER_PX / 2 * math.tan(math.radians(PX_DEG))))
"""26.52 degrees: chosen so one image pixel at the centre is exactly one px of angle
(the linear 96 * 0.28125 = 27 degrees would make a 1 px movement 0.981 image px)."""
RECONNECT_EVERY_TEXTURES = 16
"""pybullet keeps every loaded texture (~5 MB each) until the client disconnects
(resetSimulation does not free them): the scene reconnects every so many loads."""


_QUARTER_TURNS = [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)]  # (cos, sin) of k * 90 degrees


def head_frame(pan_px: float, tilt_px: float) -> np.ndarray:
    """Rotation matrix whose columns are the head's right, forward and up axes."""
    p, t = px_to_rad(pan_px), px_to_rad(tilt_px)
    cz, sz, ct, st = math.cos(p), math.sin(p), math.cos(t), math.sin(t)
    pan = np.array([[cz, sz, 0.0], [-sz, cz, 0.0], [0.0, 0.0, 1.0]])  # +pan turns +y toward +x
    tilt = np.array([[1.0, 0.0, 0.0], [0.0, ct, -st], [0.0, st, ct]])  # +tilt turns +y toward +z
    return pan @ tilt


def eye_poses(head: HeadState, distance_m: float, interocular_m: float = INTEROCULAR_M,
              right_vertical_px: float = 0.0) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(position, forward, up) of the left and right eye in render space; the right camera
    turned up by right_vertical_px (a perturbation: a vertical misalignment)."""
    frame = head_frame(head.pan, head.tilt)
    half_base = interocular_m / 2 * RENDER_RADIUS_M / distance_m
    half_verg = float(px_to_rad(head.vergence)) / 2
    poses = []
    for side in (-1.0, 1.0):  # left eye at -x turns toward +x, right eye toward -x
        position = frame @ np.array([side * half_base, 0.0, 0.0])
        forward = frame @ np.array([-side * math.sin(half_verg), math.cos(half_verg), 0.0])
        up = frame[:, 2]
        if side > 0 and right_vertical_px:
            a = float(px_to_rad(right_vertical_px))
            forward, up = math.cos(a) * forward + math.sin(a) * up, math.cos(a) * up - math.sin(a) * forward
        poses.append((position, forward, up))
    return poses


def _quaternion(rotation: np.ndarray) -> list[float]:
    w = math.sqrt(max(0.0, 1.0 + rotation[0, 0] + rotation[1, 1] + rotation[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1 + rotation[0, 0] - rotation[1, 1] - rotation[2, 2])) / 2,
                      rotation[2, 1] - rotation[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1 - rotation[0, 0] + rotation[1, 1] - rotation[2, 2])) / 2,
                      rotation[0, 2] - rotation[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1 - rotation[0, 0] - rotation[1, 1] + rotation[2, 2])) / 2,
                      rotation[1, 0] - rotation[0, 1])
    return [x, y, z, w]


class Scene:
    """One pybullet DIRECT client with the screen; renders both eyes."""

    def __init__(self, screen_width_deg: float):
        self.client = -1
        self.half_width = RENDER_RADIUS_M * math.tan(math.radians(screen_width_deg) / 2)
        self.footprint_px = 2 * self.half_width / (RENDER_RADIUS_M * math.tan(math.radians(PX_DEG)))
        self._dir = tempfile.mkdtemp(prefix="aec_textures_")
        self._loads = 0
        self._texture_key: object = None
        self._loaded: dict[object, int] = {}  # key -> texture id in the current client
        self._build()

    def _build(self) -> None:
        """A fresh pybullet client holding only the screen (the previous one, and every
        texture it loaded, is freed)."""
        if self.client >= 0:
            pybullet.disconnect(physicsClientId=self.client)
        with _quiet():
            self.client = c = pybullet.connect(pybullet.DIRECT)
        if c < 0:
            raise RuntimeError("pybullet could not start a DIRECT client")
        self._projection = pybullet.computeProjectionMatrixFOV(
            RENDER_FOV_DEG, 1.0, 0.01, 4 * RENDER_RADIUS_M, physicsClientId=c)
        h = self.half_width
        # A mesh quad with explicit UVs shows the whole texture (a GEOM_BOX shows part);
        # winding [0, 1, 2] faces the head (the reverse winding is invisible).
        shape = pybullet.createVisualShape(
            pybullet.GEOM_MESH, vertices=[[-h, 0, -h], [h, 0, -h], [h, 0, h], [-h, 0, h]],
            indices=[0, 1, 2, 0, 2, 3], uvs=[[0, 0], [1, 0], [1, 1], [0, 1]],
            normals=[[0, -1, 0]] * 4, physicsClientId=c)
        self.screen = pybullet.createMultiBody(baseVisualShapeIndex=shape, physicsClientId=c)
        self._texture_key = None
        self._loaded = {}

    def set_texture(self, texture: np.ndarray, key: object = None) -> None:
        """Show an RGB uint8 texture. A key names the texture: one this client has loaded
        already is shown again without a load (the test's stimuli come back often; within
        RECONNECT_EVERY_TEXTURES loads, so the memory bound is the same)."""
        if key is not None and key == self._texture_key:
            return
        tex = self._loaded.get(key)  # None for an unnamed texture: never stored
        if tex is None:
            if self._loads and self._loads % RECONNECT_EVERY_TEXTURES == 0:
                self._build()
            # loadTexture caches by file name, so every texture gets a new one. BMP loads ~3x
            # faster than PNG.
            path = os.path.join(self._dir, f"t{self._loads}.bmp")
            cv2.imwrite(path, texture[:, :, ::-1])
            tex = pybullet.loadTexture(path, physicsClientId=self.client)
            os.remove(path)
            self._loads += 1
            if key is not None:
                self._loaded[key] = tex
        pybullet.changeVisualShape(self.screen, -1, textureUniqueId=tex, rgbaColor=[1, 1, 1, 1],
                                   physicsClientId=self.client)
        self._texture_key = key

    def set_screen(self, azimuth_px: float, elevation_px: float, quarter_turns: int = 0) -> None:
        """Put the screen centre at this azimuth/elevation on the sphere, facing the head,
        turned by quarter_turns x 90 degrees about its normal (the square stays in place:
        four views of one texture)."""
        frame = head_frame(azimuth_px, elevation_px)
        c, s = _QUARTER_TURNS[quarter_turns % 4]
        turned = frame @ np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
        pybullet.resetBasePositionAndOrientation(
            self.screen, (frame @ np.array([0.0, RENDER_RADIUS_M, 0.0])).tolist(), _quaternion(turned),
            physicsClientId=self.client)

    def render(self, head: HeadState, distance_m: float, perturbation: Perturbation = NOMINAL
               ) -> tuple[np.ndarray, np.ndarray]:
        """The left and right eye images, (96, 96, 3) uint8 each, row 0 at the top (with
        the perturbation's geometry and right-eye optics)."""
        images = []
        for position, forward, up in eye_poses(head, distance_m, perturbation.interocular_m,
                                               perturbation.right_vertical_px):
            view = pybullet.computeViewMatrix(position.tolist(), (position + forward).tolist(), up.tolist(),
                                              physicsClientId=self.client)
            _, _, rgba, _, _ = pybullet.getCameraImage(
                RENDER_PX, RENDER_PX, view, self._projection, renderer=pybullet.ER_TINY_RENDERER,
                lightAmbientCoeff=1.0, lightDiffuseCoeff=0.0, lightSpecularCoeff=0.0, shadow=0,
                flags=pybullet.ER_NO_SEGMENTATION_MASK, physicsClientId=self.client)
            images.append(np.asarray(rgba, dtype=np.uint8).reshape(RENDER_PX, RENDER_PX, 4)[:, :, :3].copy())
        return images[0], perturbation.right_eye(images[1])

    def close(self) -> None:
        if self.client is not None and self.client >= 0:
            try:
                pybullet.disconnect(physicsClientId=self.client)
            except pybullet.error:
                pass
            self.client = -1
        shutil.rmtree(self._dir, ignore_errors=True)
