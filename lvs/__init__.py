"""lvs: learned visual servoing for navigation (Li & Kosecka, ICRA 2020) on PyBullet.

``import lvs`` registers the Gymnasium environment ``lvs/ServoNav-v0``.
"""

__version__ = "0.1.0"

from gymnasium.envs.registration import register, registry

if "lvs/ServoNav-v0" not in registry:
    register(id="lvs/ServoNav-v0", entry_point="lvs.env:ServoNavEnv", max_episode_steps=None)
