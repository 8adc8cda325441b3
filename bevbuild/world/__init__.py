"""The procedural road world (`bevbuild generate-world`): highway-env road networks, a 3D
world labelled with CARLA's semantic tags, and a ray-cast semantic LiDAR driving through it.
"""

from ..recipe import SCENARIOS
from .generate import generate_sequence, generate_world

__all__ = ["SCENARIOS", "generate_sequence", "generate_world"]
