"""CARLA 0.9.15 semantic tags: the ids the world labels its surfaces and objects with.

The one spelling of these ids in code; the table with their names, levels and colours is
`taxonomy/carla.toml` (a test holds the two to the same ids). Read by the procedural world
and by the CARLA importer: a core module, so importing it loads neither.
"""

ROAD, SIDEWALK, BUILDING, WALL, FENCE, POLE, TRAFFIC_LIGHT, TRAFFIC_SIGN = 1, 2, 3, 4, 5, 6, 7, 8
VEGETATION, TERRAIN, PEDESTRIAN, CAR, TRUCK, BUS, STATIC = 9, 10, 12, 14, 15, 16, 20
ROAD_MARKING, GROUND, BRIDGE, GUARD_RAIL = 24, 25, 26, 28

# tags whose points lie on the ground (road, sidewalk, terrain, road marking, ground)
GROUND_TAGS = (ROAD, SIDEWALK, TERRAIN, ROAD_MARKING, GROUND)
