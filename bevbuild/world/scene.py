"""The static 3D world of a layout (`build_static_world`): triangle meshes around the roads, each
triangle with its CARLA tag and an instance id (0 for surfaces, one id per object).

Roads and markings first (surfaces.py), then the dressing of the layout's style: a town
(town_dressing.py), a highway (highway_dressing.py) or open land (verges.py). Objects
(furniture.py) are placed along the road edges the layout names, and never on a road: a 2D
occupancy raster of the roads and of everything placed so far (occupancy.py) is checked
before each one. Terrain comes last, where the sensor can see it.
"""

from __future__ import annotations

from .builder import WorldBuilder
from .ground import Ground
from .highway_dressing import dress_highway
from .layout import RoadLayout
from .mesh import Mesh
from .surfaces import markings, road_surfaces, terrain
from .town_dressing import dress_town
from .verges import dress_open_land, verge_edges


def build_static_world(layout: RoadLayout, ground: Ground, seed: int) -> Mesh:
    """The labelled static mesh of a layout (deterministic for a seed)."""
    wb = WorldBuilder(layout, ground, seed)
    road_surfaces(wb)
    markings(wb)
    if not layout.edges and layout.style != "town":
        layout.edges = verge_edges(wb)
    wb.road_grid = wb.occ.grid.copy()  # the roads alone, before any object
    if layout.style == "town":
        dress_town(wb)
    elif layout.style == "highway":
        dress_highway(wb)
    else:
        dress_open_land(wb)
    terrain(wb)
    return wb.mb.build()
