"""Images shown on the screen: their sources, random crops, the fixed test set, and the
texture prefilter that keeps TinyRenderer's nearest-neighbour sampling from aliasing.

`--stimuli` names the source (docs/simulator.md): a folder of images; `builtin` (the
default, also ""), 5 colour photos inside scikit-image's wheel; `skimage`, every textured
image scikit-image ships under a permissive licence; `procedural`, 1/f textures with
random phases, a new one per crop; or a mixture, `a+b` (equal shares) or `a:3+b:1`.
Nothing is downloaded. Every source's test crops are fixed and apart from its training
crops: a photo's test crops are seeded crops of it (TEST_SEED), a procedural source's
test textures come from held-back seeds that no training draw can give.
"""

from __future__ import annotations

import functools
from pathlib import Path

import cv2
import numpy as np

BUILTIN_PHOTOS = ("astronaut.png", "chelsea.png", "coffee.png", "ihc.png", "motorcycle_left.png")
"""scikit-image's colour photos with texture everywhere. Left out: hubble_deep_field and
retina (mostly black), rocket (mostly sky: 97 % of its crops fail MIN_TEXTURE), where a
crop carries no disparity or motion; motorcycle_right (the scene of motorcycle_left)."""
SKIMAGE_IMAGES = ("astronaut.png", "brick.png", "camera.png", "chelsea.png", "coffee.png", "coins.png", "grass.png",
                  "gravel.png", "hubble_deep_field.jpg", "ihc.png", "motorcycle_left.png", "text.png")
"""Every image in scikit-image's wheel (0.26) that is a photo or texture, is released under CC0
or into the public domain (or, as 3 of the built-in photos, with "no known copyright
restrictions"; motorcycle_left: the Middlebury 2014 stereo set), and whose random crops pass
MIN_TEXTURE (>= 71 % of 150). Licences and the images left out: docs/simulator.md."""
SOURCES = ("builtin", "skimage", "procedural")
"""The --stimuli sources by name (anything else is a folder)."""
MIN_TEXTURE = 5.0
"""A crop is used only if the middle of the screen, where the eyes look, is textured
along both axes: the median over 16x16-px blocks of the central half (at the 192 px the
screen spans) of min(mean squared grey-level gradient along x, along y) must reach
this. A patch of uniform sky carries no disparity or motion, and edges of a single
orientation hide the motion along them (the aperture problem). Measured on 300 random
crops each: rejects 97 % of the rocket photo's, 7 % of the coffee's, 2 % of the cat's."""
TEXTURE_TRIES = 30
TEST_SEED = 20_21
"""Seed of the fixed test crops: independent of the run seed, so every run is tested alike."""
MIN_SIDE = 64




class StimulusError(ValueError):
    """The stimulus folder or one of its files cannot be used."""


def _read_image(path: Path) -> np.ndarray:
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as e:
        raise StimulusError(f"{path}: not readable ({e.strerror})") from e
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if image is None:
        raise StimulusError(f"{path}: not an image (cannot be decoded)")
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    elif image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    else:
        image = cv2.cvtColor(image[:, :, :3], cv2.COLOR_BGR2RGB)
    if image.dtype != np.uint8:  # 16-bit photos: keep the top 8 bits
        image = (image / (np.iinfo(image.dtype).max / 255.0)).round().astype(np.uint8)
    if min(image.shape[:2]) < MIN_SIDE:
        raise StimulusError(f"{path}: image is {image.shape[1]}x{image.shape[0]}, "
                            f"smaller than {MIN_SIDE} px on a side")
    return np.ascontiguousarray(image)


class ImageSource:
    """The images of a folder (every file checked at construction, not mid-run), or named
    files of scikit-image's wheel."""

    def __init__(self, folder: str = "", builtin: tuple[str, ...] = BUILTIN_PHOTOS):
        if folder:
            root = Path(folder)
            if not root.is_dir():
                raise StimulusError(f"stimulus folder {folder!r} does not exist or is not a folder (or a source: "
                                    f"{', '.join(SOURCES)}; a mixture: a+b)")
            try:
                files = sorted(p for p in root.rglob("*")
                               if not p.is_dir() and not any(part.startswith(".") for part in p.relative_to(root).parts))
            except OSError as e:
                raise StimulusError(f"stimulus folder {folder!r} cannot be read: {e.strerror}") from e
            if not files:
                raise StimulusError(f"stimulus folder {folder!r} holds no images")
            for path in files:
                _read_image(path)  # decodes once: a bad file fails now, not mid-run
            self.names = [str(p.relative_to(root)) for p in files]
            self._paths: list[Path] | None = files
            self._arrays: list[np.ndarray] = []
        else:
            import skimage.data  # the photos are files inside the installed wheel

            root = Path(skimage.data.__file__).parent
            self.names = [n.rsplit(".", 1)[0] for n in builtin]
            self._paths = None
            self._arrays = [_read_image(root / n) for n in builtin]

    def __len__(self) -> int:
        return len(self.names)

    def image(self, index: int) -> np.ndarray:
        if self._paths is None:
            return self._arrays[index]
        return _cached_read(self._paths[index])

    def random_crop(self, rng: np.random.Generator) -> tuple[np.ndarray, str]:
        """A textured square crop of a random image, 50-100 % of its short side, randomly flipped."""
        index = int(rng.integers(len(self)))
        return _textured_crop(self.image(index), rng), self.names[index]

    def test_crop(self, k: int) -> tuple[np.ndarray, str]:
        """Test stimulus k: the same crop for every run (images taken in turn)."""
        index = k % len(self)
        return _textured_crop(self.image(index), np.random.default_rng([TEST_SEED, k])), self.names[index]


class StimulusSet:
    """The screen's images: one source, or a mixture of sources (see the module doc). A
    mixture draws each training crop's source by the shares (with the crop's own stream) and
    takes test stimulus k from source k mod n, so its test set holds every source's."""

    def __init__(self, spec: str = ""):
        self.spec = spec
        self.sources, shares = [], []
        for part in _parts(spec):
            name, weight = part
            self.sources.append(_source(name))
            shares.append(weight)
        self.shares = np.array(shares) / sum(shares)
        self.names = [n for source in self.sources for n in source.names]

    def __len__(self) -> int:
        return len(self.names)

    def image(self, index: int) -> np.ndarray:
        """The index-th image of a set of images (one image source)."""
        return self.sources[0].image(index)

    def random_crop(self, rng: np.random.Generator) -> tuple[np.ndarray, str]:
        if len(self.sources) == 1:  # (one source draws as it always has)
            return self.sources[0].random_crop(rng)
        return self.sources[int(rng.choice(len(self.sources), p=self.shares))].random_crop(rng)

    def test_crop(self, k: int) -> tuple[np.ndarray, str]:
        n = len(self.sources)
        return self.sources[k % n].test_crop(k // n)


def _parts(spec: str) -> list[tuple[str, float]]:
    """--stimuli as (source or folder, share) pairs: "" and a folder are one source."""
    if not spec or Path(spec).is_dir() or "+" not in spec and ":" not in spec:
        return [(spec, 1.0)]
    parts = []
    for item in spec.split("+"):
        name, sep, weight = item.rpartition(":") if ":" in item and not Path(item).is_dir() else (item, "", "")
        try:
            share = float(weight) if sep else 1.0
        except ValueError:
            share = -1.0
        if not name or not share > 0:
            raise StimulusError(f"--stimuli {spec!r}: a mixture is SOURCE[:SHARE]+SOURCE[:SHARE], the shares > 0 "
                                f"(SOURCE: {', '.join(SOURCES)} or a folder), got {item!r}")
        parts.append((name, share))
    return parts


def _source(name: str):
    if name in ("", "builtin"):
        return ImageSource()
    if name == "skimage":
        return ImageSource(builtin=SKIMAGE_IMAGES)
    if name == "procedural":
        from aec_dist.sim.procedural import ProceduralSource  # (it reads this module's texture test)

        return ProceduralSource()
    return ImageSource(name)


def absolute_spec(spec: str) -> str:
    """--stimuli with its folders as absolute paths (actors do not run in the launcher's folder)."""
    parts = _parts(spec) if spec else []
    if not parts:
        return spec
    out = [(name if name in SOURCES or not name else str(Path(name).absolute()), share) for name, share in parts]
    if len(out) == 1 and ("+" not in spec and ":" not in spec or Path(spec).is_dir()):
        return out[0][0]
    return "+".join(f"{name}:{share:g}" if share != 1.0 else name for name, share in out)


@functools.lru_cache(maxsize=64)
def _cached_read(path: Path) -> np.ndarray:
    return _read_image(path)


def texture_energy(crop: np.ndarray) -> float:
    """The MIN_TEXTURE measure of a crop (grey levels^2 per px^2)."""
    grey = cv2.resize(crop, (192, 192), interpolation=cv2.INTER_AREA).astype(np.float32).mean(axis=2)
    centre = cv2.GaussianBlur(grey, (0, 0), 0.5)[48:144, 48:144]  # the prefilter's band limit
    ex = np.square(np.diff(centre, axis=1))[:80, :80].reshape(5, 16, 5, 16).mean(axis=(1, 3))
    ey = np.square(np.diff(centre, axis=0))[:80, :80].reshape(5, 16, 5, 16).mean(axis=(1, 3))
    return float(np.median(np.minimum(ex, ey)))


def _textured_crop(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The first of up to TEXTURE_TRIES random crops textured along both axes (or the
    most textured one, for an image that has none)."""
    best, best_energy = None, -1.0
    for _ in range(TEXTURE_TRIES):
        crop = _crop(image, rng)
        energy = texture_energy(crop)
        if energy >= MIN_TEXTURE:
            return crop
        if energy > best_energy:
            best, best_energy = crop, energy
    return best


def _crop(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    h, w = image.shape[:2]
    side = int(rng.integers(min(h, w) // 2, min(h, w) + 1))
    y, x = int(rng.integers(h - side + 1)), int(rng.integers(w - side + 1))
    crop = image[y:y + side, x:x + side]
    if rng.random() < 0.5:
        crop = crop[:, ::-1]
    if rng.random() < 0.5:
        crop = crop[::-1]
    return np.ascontiguousarray(crop)


def make_texture(crop: np.ndarray, footprint_px: float, size: int) -> np.ndarray:
    """Prefilter a crop into a texture of size x size texels.

    footprint_px: how many eye pixels the screen spans. The crop is resampled to 2
    samples per pixel, band-limited with a Gaussian of sigma 0.5 px, then upsampled far
    above the footprint. Nearest-neighbour sampling of the result is then a good point
    sample of a ~1 px band-limited image, so a sub-pixel eye movement moves the image
    smoothly. (Prefiltering at exactly one texel per pixel makes sharpness depend on
    the sub-pixel phase, which the autoencoders then mistake for disparity: NOTES.)
    """
    samples = max(8, int(round(2 * footprint_px)))
    side = crop.shape[0]
    interp = cv2.INTER_AREA if side > samples else cv2.INTER_CUBIC
    band = cv2.resize(crop, (samples, samples), interpolation=interp)
    band = cv2.GaussianBlur(band, (0, 0), sigmaX=1.0, borderType=cv2.BORDER_REFLECT)
    # uint8 in, uint8 out: cv2 rounds and saturates, ~10x faster than float arrays.
    return cv2.resize(band, (size, size), interpolation=cv2.INTER_CUBIC)
