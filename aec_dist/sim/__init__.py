"""The simulated binocular head: pybullet scene, joints, retina, stimuli, Gymnasium env."""

from aec_dist.sim.env import BinocularHeadEnv
from aec_dist.sim.head import ACTIONS, JOINTS, PX_DEG, fixation_vergence_px
from aec_dist.sim.stimuli import StimulusError, StimulusSet

__all__ = ["ACTIONS", "JOINTS", "PX_DEG", "BinocularHeadEnv", "StimulusError", "StimulusSet",
           "fixation_vergence_px"]
