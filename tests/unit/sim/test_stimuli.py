"""Stimuli: bundled photos, user folders, fixed test crops, and bad input at start-up."""

import cv2
import numpy as np
import pytest

from aec_dist.config import Config, ConfigError
from aec_dist.sim import BinocularHeadEnv
from aec_dist.sim.stimuli import StimulusError, StimulusSet, make_texture


def test_builtin_photos_are_colour_and_local(stimuli):
    assert len(stimuli) >= 5
    for i in range(len(stimuli)):
        image = stimuli.image(i)
        assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
        assert image.std(axis=(0, 1)).min() > 10  # textured, not blank


def test_test_crops_are_fixed_and_training_crops_vary(stimuli):
    other = StimulusSet()
    for k in range(20):
        a, name_a = stimuli.test_crop(k)
        b, name_b = other.test_crop(k)
        np.testing.assert_array_equal(a, b)
        assert name_a == name_b
    rng = np.random.default_rng(0)
    crops = [stimuli.random_crop(rng)[0] for _ in range(5)]
    assert len({c.shape for c in crops}) > 1


def test_texture_prefilter_band_limits(stimuli):
    crop, _ = stimuli.test_crop(0)
    texture = make_texture(crop, footprint_px=190, size=1024)
    assert texture.shape == (1024, 1024, 3) and texture.dtype == np.uint8
    # No energy above ~1 cycle per pixel: at 1024/190 texels per pixel the texture is
    # smooth at the texel scale (neighbouring texels differ little).
    assert np.abs(np.diff(texture.astype(float), axis=1)).mean() < 3.0


def test_user_folder(tmp_path):
    image = (np.random.default_rng(0).random((120, 160, 3)) * 255).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), image)
    (tmp_path / "sub").mkdir()
    cv2.imwrite(str(tmp_path / "sub" / "b.jpg"), image[:, :, 0])  # grey becomes RGB
    s = StimulusSet(str(tmp_path))
    assert s.names == ["a.png", "sub/b.jpg"]
    assert s.image(1).shape == (120, 160, 3)
    env = BinocularHeadEnv(Config(stimuli=str(tmp_path)))
    env.reset(seed=0)
    env.close()


@pytest.mark.parametrize("case", ["missing", "empty", "not_image", "tiny", "unreadable"])
def test_bad_stimulus_folder_fails_at_start(tmp_path, case):
    folder = tmp_path / "imgs"
    if case != "missing":
        folder.mkdir()
    if case == "not_image":
        cv2.imwrite(str(folder / "ok.png"), np.zeros((100, 100, 3), np.uint8))
        (folder / "notes.png").write_text("this is not an image")
    if case == "tiny":
        cv2.imwrite(str(folder / "small.png"), np.zeros((20, 20, 3), np.uint8))
    if case == "unreadable":  # a link to nothing (a mode-000 file is readable by root)
        cv2.imwrite(str(folder / "x.png"), np.zeros((100, 100, 3), np.uint8))
        (folder / "y.png").symlink_to(folder / "gone.png")
    message = {"missing": "does not exist", "empty": "holds no images", "not_image": "notes.png: not an image",
               "tiny": "smaller than", "unreadable": "not readable"}[case]
    with pytest.raises(StimulusError, match=message):
        BinocularHeadEnv(Config(stimuli=str(folder)))


@pytest.mark.parametrize("field,value,message", [
    ("screen_distance_min", -1.0, "screen_distance_min must be > 0"),
    ("screen_distance_max", 0.2, "screen_distance_max"),
    ("epsilon", 1.5, "epsilon must be in"),
    ("reward", "older", "reward must be one of"),
    ("episode_length", 0, "episode_length must be > 0"),
    ("batch_size", 2000, "batch_size"),
    ("texture_size", 10, "texture_size"),
    ("seed", 1.5, "seed must be int"),
    ("grpc_address", "nope", "grpc_address must be host:port"),
])
def test_out_of_range_configuration(field, value, message):
    with pytest.raises(ConfigError, match=message):
        Config(**{field: value})


def test_crops_are_textured_along_both_axes(stimuli):
    from aec_dist.sim.stimuli import MIN_TEXTURE, texture_energy

    rng = np.random.default_rng(1)
    for _ in range(40):
        assert texture_energy(stimuli.random_crop(rng)[0]) >= MIN_TEXTURE
    for k in range(20):
        assert texture_energy(stimuli.test_crop(k)[0]) >= MIN_TEXTURE
    # a uniform image has no textured crop: the most textured one is used, not a hang
    flat = np.full((200, 200, 3), 90, np.uint8)
    from aec_dist.sim.stimuli import _textured_crop

    assert _textured_crop(flat, rng).shape[2] == 3


def test_the_skimage_source_is_every_permissive_textured_image_of_the_wheel():
    from aec_dist.sim.stimuli import SKIMAGE_IMAGES

    s = StimulusSet("skimage")
    assert len(s) == len(SKIMAGE_IMAGES) == 12 and {"grass", "gravel", "brick", "camera", "coffee"} <= set(s.names)
    for i in range(len(s)):
        assert s.image(i).dtype == np.uint8 and s.image(i).shape[2] == 3


def test_procedural_textures_have_a_1_over_f_spectrum_and_a_test_set_of_their_own():
    from aec_dist.sim.stimuli import MIN_TEXTURE, texture_energy

    s, rng = StimulusSet("procedural"), np.random.default_rng(0)
    train = [s.random_crop(rng) for _ in range(8)]
    assert len({name for _, name in train}) == 8 and all(name.startswith("1/f#") for _, name in train)
    assert all(texture_energy(t) >= MIN_TEXTURE for t, _ in train)
    tests = [StimulusSet("procedural").test_crop(k) for k in range(4)]
    for k, (texture, name) in enumerate(tests):  # fixed: the same for every run
        np.testing.assert_array_equal(texture, s.test_crop(k)[0])
        assert name == f"1/f-test{k}"
        assert not any(np.array_equal(texture, t) for t, _ in train)
    # the radially averaged amplitude falls as 1/f^alpha, alpha in [0.8, 1.3] (natural images: ~1)
    for texture, _ in train:
        grey = texture.mean(axis=2) - texture.mean()
        amplitude = np.abs(np.fft.fft2(grey))
        f = np.hypot(*np.meshgrid(np.fft.fftfreq(grey.shape[0]), np.fft.fftfreq(grey.shape[1]), indexing="ij"))
        bands = np.geomspace(0.01, 0.3, 9)
        means = [amplitude[(f >= lo) & (f < hi)].mean() for lo, hi in zip(bands, bands[1:])]
        slope = np.polyfit(np.log(np.sqrt(bands[1:] * bands[:-1])), np.log(means), 1)[0]
        assert -1.5 < slope < -0.6, slope


def test_a_mixture_draws_from_every_source_and_tests_on_each_in_turn():
    s, rng = StimulusSet("procedural:1+builtin:3"), np.random.default_rng(1)
    np.testing.assert_allclose(s.shares, [0.25, 0.75])
    names = [s.random_crop(rng)[1] for _ in range(200)]
    procedural = sum(n.startswith("1/f#") for n in names) / len(names)
    assert 0.15 < procedural < 0.35  # ~ its share
    assert [s.test_crop(k)[1] for k in range(4)] == ["1/f-test0", "astronaut", "1/f-test1", "chelsea"]
    one = StimulusSet("builtin")  # a single source draws as the default always has
    a, b = np.random.default_rng(3), np.random.default_rng(3)
    np.testing.assert_array_equal(one.random_crop(a)[0], StimulusSet().random_crop(b)[0])


@pytest.mark.parametrize("spec,message", [
    ("procedural:0+builtin", "the shares > 0"), ("procedural:x+builtin", "SOURCE[:SHARE]"),
    ("procedural+nowhere", "'nowhere' does not exist"), ("+builtin", "SOURCE[:SHARE]"),
])
def test_a_bad_mixture_is_a_clear_error(spec, message):
    with pytest.raises(StimulusError, match=message.replace("[", r"\[")):
        StimulusSet(spec)


def test_stimulus_folders_become_absolute_and_sources_stay_names(tmp_path, monkeypatch):
    from aec_dist.sim.stimuli import absolute_spec

    (tmp_path / "images").mkdir()
    monkeypatch.chdir(tmp_path)
    assert absolute_spec("") == "" and absolute_spec("procedural") == "procedural"
    assert absolute_spec("images") == str(tmp_path / "images")
    assert absolute_spec("procedural:2+images") == f"procedural:2+{tmp_path / 'images'}"
