"""The binocular head as a Gymnasium environment (SPEC §2-§5, §9's controlled errors).

The observation is what the agent sees: the parvo and magno stacks at both scales.
The ground truth (vergence error in px, pan/tilt speed errors in px/iteration) is in
`info["errors"]` and `env.errors()`, for tests and evaluation only. There is no
extrinsic reward: the agent's reward is intrinsic, computed from its own encoders,
so `step` returns 0.0.
"""

from __future__ import annotations

import collections
import copy
import math
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from aec_dist.config import Config
from aec_dist.sim.head import ACTIONS, JOINTS, Head, fixation_vergence_px
from aec_dist.sim.perturb import NOMINAL, Perturbation
from aec_dist.sim.retina import SIDE, magno_stack, parvo_of_magno, retina_frame
from aec_dist.sim.scene import Scene
from aec_dist.sim.stimuli import StimulusSet, make_texture

CONTROLLED_OPTIONS = {"stimulus", "distance", "pan_error", "tilt_error", "vergence_error"}


def generator(state: dict[str, Any]) -> np.random.Generator:
    """A numpy Generator in the state `bit_generator.state` gave (a JSON round trip keeps it)."""
    bits = getattr(np.random, state["bit_generator"])()
    bits.state = state
    return np.random.Generator(bits)


def observation(magno: np.ndarray) -> dict[str, np.ndarray]:
    parvo = parvo_of_magno(magno)
    return {"parvo_fine": parvo[0], "parvo_coarse": parvo[1],
            "magno_fine": magno[0], "magno_coarse": magno[1]}


@dataclass
class EpisodeState:
    """Everything a controlled episode's next step depends on (`episode_state`/`restore`):
    the evaluation plays many episodes of one stimulus in lockstep on one simulator."""

    head: Any
    iteration: int
    distance: float
    screen_speed: np.ndarray
    quarter_turns: int
    test_stimulus: int
    current: np.ndarray
    magno: np.ndarray
    images: Any


class BinocularHeadEnv(gym.Env):
    """reset() starts an episode, step(action) moves the three joints one iteration.

    action: MultiDiscrete([9, 9, 9]), indices into ACTIONS for (pan, tilt, vergence).
    reset(options=...) sets controlled errors (SPEC §9): `stimulus` (test stimulus
    index), `distance` (m), and one or more of `vergence_error` (px),
    `pan_error`/`tilt_error` (px/iteration: eyes at rest, screen moving at -error).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, config: Config | None = None, stimuli: StimulusSet | None = None, frame_cache: int = 0,
                 render_mode: str | None = "rgb_array"):
        """frame_cache: keep this many retina frames of controlled episodes (12 KiB each),
        least recently used first out: an evaluator's episodes repeat many of their states
        from one evaluation to the next (every reset's two frames, and whatever the greedy
        policy does alike), and a render costs ~3.4 ms."""
        self.config = config or Config()
        self._frames: collections.OrderedDict | None = collections.OrderedDict() if frame_cache else None
        self._frame_cache_size = frame_cache
        self.stimuli = stimuli if stimuli is not None else StimulusSet(self.config.stimuli)
        self.head = Head(self.config.pan_tilt_range_deg, self.config.vergence_max_deg)
        self.scene = Scene(self.config.screen_width_deg)
        box = lambda c: gym.spaces.Box(0, 255, (c, SIDE, SIDE), np.uint8)  # noqa: E731
        self.observation_space = gym.spaces.Dict(
            parvo_fine=box(6), parvo_coarse=box(6), magno_fine=box(12), magno_coarse=box(12))
        self.action_space = gym.spaces.MultiDiscrete([len(ACTIONS)] * len(JOINTS))
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be 'rgb_array' or None, got {render_mode!r}")
        self.render_mode = render_mode
        self._test_textures: dict[int, tuple[np.ndarray, str]] = {}
        self._turns_left: list[int] = []
        self._crop_name = ""
        self._crop_state: dict | None = None  # the stream's state where it drew the crop on the screen
        self.textures_loaded = 0
        """Training crops loaded so far (the episode's crop, with stimulus_name, for the logs)."""
        self._test_stimulus = -1  # the test stimulus on the screen, -1 for a training crop
        self.quarter_turns = 0
        self.iteration = 0
        self.distance = self.config.eval_distance
        self.screen_speed = np.zeros(2)
        self.stimulus_name = ""
        self.images: tuple[np.ndarray, np.ndarray] | None = None
        self._magno: np.ndarray | None = None
        self.perturbation = NOMINAL

    def set_perturbation(self, perturbation: Perturbation) -> None:
        """Change the head's body or optics (sim/perturb.py) from the next reset or step on."""
        if perturbation != self.perturbation:
            self.perturbation = perturbation
            self.head.gains, self.head.drifts = perturbation.gains, perturbation.drifts
            if self._frames is not None:
                self._frames.clear()  # frames rendered with the old optics or geometry

    # --- episode ---
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """A seed starts a new reproducible sequence of episodes (and a new texture);
        without one, the sequence goes on from the environment's own random state."""
        super().reset(seed=seed)
        if seed is not None:
            self._turns_left = []
        rng, cfg = self.np_random, self.config
        options = dict(options or {})
        unknown = set(options) - CONTROLLED_OPTIONS
        if unknown:
            raise ValueError(f"unknown reset option(s): {', '.join(sorted(unknown))}")
        if options:
            self._set_stimulus(options.get("stimulus", 0))
            self.distance = float(options.get("distance", cfg.eval_distance))
            if self.distance <= 0:
                raise ValueError(f"distance must be > 0, got {self.distance}")
            # Eyes at rest, screen moving at -error: the speed error is +error.
            self.screen_speed = -np.array([float(options.get("pan_error", 0.0)),
                                           float(options.get("tilt_error", 0.0))])
            vergence = self._fixation(self.distance) + float(options.get("vergence_error", 0.0))
        else:
            self._next_view(rng)
            self.distance = float(rng.uniform(cfg.screen_distance_min, cfg.screen_distance_max))
            speed = rng.uniform(0.0, cfg.screen_speed_max)
            direction = rng.uniform(0.0, 2 * math.pi)
            self.screen_speed = speed * np.array([math.cos(direction), math.sin(direction)])
            # The initial vergence fixates an independent random distance.
            vergence = self._fixation(rng.uniform(cfg.screen_distance_min, cfg.screen_distance_max))
        self.head.reset(vergence)
        self.iteration = 0
        # Two frames before the first decision: the screen starts straight ahead and
        # makes one move while the eyes rest, so the first magno input shows motion.
        previous = self._look_at(0)
        self._current = self._look_at(1)
        self._magno = magno_stack(previous, self._current)
        return observation(self._magno), self._info()

    def step(self, action):
        self._apply(action)
        previous, self._current = self._current, self._look_at(self.iteration + 1)
        self._magno = magno_stack(previous, self._current)
        truncated = self.iteration >= self.config.episode_length
        return observation(self._magno), 0.0, False, truncated, self._info()

    def move(self, action) -> None:
        """Move the joints one iteration without rendering what the eyes then see: the
        errors after it are known (errors()), the observation is not (an evaluation's last
        iteration, whose frame no decision reads; a render is ~3.4 ms)."""
        self._apply(action)
        self._magno = self._current = self.images = None

    def _apply(self, action) -> None:
        action = np.asarray(action)
        if action.shape != (len(JOINTS),) or not self.action_space.contains(action.astype(np.int64)):
            raise ValueError(f"action must be 3 indices in [0, {len(ACTIONS) - 1}], got {action!r}")
        self.head.apply(action)
        self.iteration += 1

    # --- ground truth (never part of the observation) ---
    def errors(self) -> dict[str, float]:
        s = self.head.state
        return {"pan": s.pan_speed - float(self.screen_speed[0]),
                "tilt": s.tilt_speed - float(self.screen_speed[1]),
                "vergence": s.vergence - self._fixation(self.distance)}

    def _fixation(self, distance: float) -> float:
        """The vergence that fixates the screen centre, with the head's true interocular distance."""
        return fixation_vergence_px(distance, self.perturbation.interocular_m)

    def episode_state(self) -> EpisodeState:
        """A copy of the state of a controlled episode (reset with options)."""
        if self._test_stimulus < 0:
            raise ValueError("only controlled episodes (reset with a test stimulus) can be saved and restored")
        return EpisodeState(copy.copy(self.head.state), self.iteration, self.distance, self.screen_speed.copy(),
                            self.quarter_turns, self._test_stimulus, self._current, self._magno, self.images)

    def restore(self, state: EpisodeState) -> None:
        """Continue the controlled episode `state` was saved from (its test stimulus shown again if need be)."""
        self._set_stimulus(state.test_stimulus)
        self.head.state = copy.copy(state.head)
        self.iteration, self.distance, self.quarter_turns = state.iteration, state.distance, state.quarter_turns
        self.screen_speed = state.screen_speed.copy()
        self._current, self._magno, self.images = state.current, state.magno, state.images

    def magno(self) -> np.ndarray:
        """The current magno stack (2 scales, 12, 32, 32) uint8: the replay's compact form."""
        return self._magno

    def render(self) -> np.ndarray:
        """Both eyes' 96x96 images side by side (left | right)."""
        assert self._magno is not None, "call reset() first"
        if self.images is None:  # the current frame came from the frame cache
            self._place_screen(self.iteration + 1)
            self.images = self.scene.render(self.head.state, self.distance, self.perturbation)
        return np.concatenate(self.images, axis=1)

    def close(self) -> None:
        self.scene.close()

    # --- internals ---
    def _info(self) -> dict[str, Any]:
        return {"errors": self.errors(), "stimulus": self.stimulus_name, "distance": self.distance,
                "screen_speed": self.screen_speed.tolist(), "iteration": self.iteration}

    def _next_view(self, rng: np.random.Generator) -> None:
        """Training episodes: a new textured crop every episodes_per_texture episodes, shown
        turned by a different multiple of 90 degrees each time (a texture load costs ~20 ms,
        five iterations' rendering; the turns also balance horizontal and vertical structure:
        the four turns in a random order, again after every four episodes of one crop)."""
        self._test_stimulus = -1
        if not self._turns_left:
            self._crop_state = rng.bit_generator.state
            crop, self._crop_name = self.stimuli.random_crop(rng)
            self.scene.set_texture(make_texture(crop, self.scene.footprint_px, self.config.texture_size))
            self.textures_loaded += 1
            n = self.config.episodes_per_texture
            perms = [rng.permutation(4) for _ in range(-(-n // 4))]
            # popped from the end: the first permutation first (for 4, the draws and order of earlier releases)
            self._turns_left = [int(t) for perm in reversed(perms) for t in perm][-n:]
        self.quarter_turns = int(self._turns_left.pop())
        self.stimulus_name = f"{self._crop_name}@{90 * self.quarter_turns}deg"

    def stream_state(self) -> dict[str, Any]:
        """Between training episodes: everything the next ones draw from (the random state, the
        crop on the screen and its turns to come), JSON-able, for `restore_stream`."""
        return {"rng": self.np_random.bit_generator.state, "turns_left": list(self._turns_left),
                "crop_state": self._crop_state, "textures_loaded": self.textures_loaded}

    def restore_stream(self, state: dict[str, Any]) -> None:
        """Go on with the training episodes `state` was taken before: the same draws, and the
        same crop on the screen (drawn again from the state it was drawn from)."""
        self.np_random = generator(state["rng"])
        self._turns_left = [int(t) for t in state["turns_left"]]
        self._crop_state = state["crop_state"]
        if self._turns_left:
            crop, self._crop_name = self.stimuli.random_crop(generator(self._crop_state))
            self.scene.set_texture(make_texture(crop, self.scene.footprint_px, self.config.texture_size))
        self.textures_loaded = int(state["textures_loaded"])

    def _set_stimulus(self, k: int) -> None:
        self._turns_left = []  # the screen shows a test texture now: the next training episode loads anew
        self.quarter_turns = 0
        k = int(k)
        n = max(self.config.eval_stimuli, self.config.eval_large_stimuli)
        if not 0 <= k < n:
            raise ValueError(f"stimulus must be in [0, {n}), got {k}")
        if k not in self._test_textures:
            crop, name = self.stimuli.test_crop(k)
            texture = make_texture(crop, self.scene.footprint_px, self.config.texture_size)
            self._test_textures[k] = (texture, f"test{k}:{name}")
        texture, self.stimulus_name = self._test_textures[k]
        self.scene.set_texture(texture, key=("test", k))
        self._test_stimulus = k

    def _place_screen(self, moves: int) -> tuple[float, float]:
        """Frame t shows the screen after t + 1 moves (frame -1, before the first decision,
        shows it at the start, straight ahead)."""
        azimuth, elevation = float(self.screen_speed[0] * moves), float(self.screen_speed[1] * moves)
        self.scene.set_screen(azimuth, elevation, self.quarter_turns)
        return azimuth, elevation

    def _look_at(self, moves: int) -> np.ndarray:
        """The retina frame with the screen after `moves` moves. A controlled episode's
        frame is a function of (test stimulus, turn, distance, screen position, pan, tilt,
        vergence) only: with a frame cache, one seen before is not rendered again."""
        pose = self._place_screen(moves)
        key = None
        if self._frames is not None and self._test_stimulus >= 0:
            s = self.head.state
            key = (self._test_stimulus, self.quarter_turns, self.distance, *pose, s.pan, s.tilt, s.vergence)
            frame = self._frames.get(key)
            if frame is not None:
                self._frames.move_to_end(key)
                self.images = None  # rendered again if render() asks for them
                return frame
        self.images = self.scene.render(self.head.state, self.distance, self.perturbation)
        frame = retina_frame(*self.images)
        if key is not None:
            self._frames[key] = frame
            if len(self._frames) > self._frame_cache_size:
                self._frames.popitem(last=False)
        return frame
