"""aec_dist: distributed, asynchronous Active Efficient Coding for a binocular robot head.

Importing it registers the simulator with Gymnasium:

    import gymnasium, aec_dist
    env = gymnasium.make("aec_dist/BinocularHead-v0")
"""

__version__ = "0.1.0"

ENV_ID = "aec_dist/BinocularHead-v0"


def _register() -> None:
    import gymnasium

    if ENV_ID not in gymnasium.registry:
        # BinocularHeadEnv(config=Config(...), stimuli=..., frame_cache=...): make() passes kwargs on
        gymnasium.register(id=ENV_ID, entry_point="aec_dist.sim.env:BinocularHeadEnv")


_register()
