"""The static street: its cross-section, road surface, markings, curbs, sidewalks, buildings,
trees, poles and lamps.

The street runs along world +x. Cross-section from the centre line outwards, on each side:
travel lanes | bike lane | parking lane | curb | sidewalk | buildings on terrain. Traffic keeps
right: lanes at y < 0 drive +x, lanes at y > 0 drive -x (with an odd lane count the extra lane
goes +x, the ego's direction). Each part is one ``Part``: an instance with a class and a
world-frame mesh. The road is one instance, the markings one, each side's sidewalk and curb one,
each building, tree and pole its own.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import classes as C
from .config import SceneConfig
from .meshes import Mesh, box, concat, prism, quad, sphere
from .palette import PALETTES, jitter, pick

CURB_HEIGHT = 0.15
CURB_WIDTH = 0.25
BIKE_LANE = 1.6
PARKING_LANE = 2.3
MARK_Z = 0.012  # markings float just above the asphalt, so they are hit first
MARK_W = 0.15


@dataclass
class Part:
    """A static instance: class, world-frame mesh; ``name`` for humans."""

    class_id: int
    mesh: Mesh
    name: str


@dataclass
class Street:
    """Where things go, in world metres; the agents read it to stay in their lanes."""

    x_min: float
    x_max: float
    lane_width: float
    lane_y: np.ndarray  # (n,) centre of each travel lane
    lane_dir: np.ndarray  # (n,) +1 drives +x, -1 drives -x
    travel_half: float  # |y| of the outer edge of the travel lanes
    road_half: float  # |y| of the curb face
    sidewalk: tuple[float, float]  # |y| range of the walkable sidewalk
    crosswalk_x: list[float] = field(default_factory=list)
    ego_lane: int = 0

    @property
    def num_lanes(self) -> int:
        return len(self.lane_y)

    def bike_lane_y(self, side: int) -> float:
        return side * (self.travel_half + BIKE_LANE / 2)

    def parking_y(self, side: int) -> float:
        return side * (self.travel_half + BIKE_LANE + PARKING_LANE / 2)

    def ground_z(self, y: np.ndarray) -> np.ndarray:
        """Surface height at lateral position ``y``: 0 on the road, the curb height beyond it."""
        return np.where(np.abs(y) > self.road_half, CURB_HEIGHT, 0.0)

    def summary(self) -> dict:
        return dict(x_min=float(self.x_min), x_max=float(self.x_max), lane_y=self.lane_y.tolist(),
                    lane_dir=self.lane_dir.astype(int).tolist(), road_half=float(self.road_half),
                    crosswalk_x=[float(x) for x in self.crosswalk_x], ego_lane=int(self.ego_lane))


TILE = 10.0  # long surfaces are cut into tiles: long thin triangles make a slow BVH


def _tiles(x0: float, x1: float) -> list[tuple[float, float]]:
    edges = np.linspace(x0, x1, max(1, int(np.ceil((x1 - x0) / TILE))) + 1)
    return list(zip(edges[:-1], edges[1:]))


def tiled_quad(x0, x1, y0, y1, z, color) -> Mesh:
    return concat([quad(a, b, y0, y1, z, color) for a, b in _tiles(x0, x1)])


def tiled_box(x0, x1, y0, y1, z0, z1, color) -> Mesh:
    return concat([box((b - a, y1 - y0, z1 - z0), ((a + b) / 2, (y0 + y1) / 2, (z0 + z1) / 2), color)
                   for a, b in _tiles(x0, x1)])


def street_extent(cfg: SceneConfig) -> tuple[float, float]:
    """x range of the built-up street; long sequences get a longer street ahead of the ego."""
    length = max(cfg.street_length_m, cfg.ego_speed_mps * cfg.duration_s + 140.0)
    return -60.0, length - 60.0


def build_street(cfg: SceneConfig, rng: np.random.Generator) -> tuple[Street, list[Part]]:
    """Lay out the street for ``cfg``; returns its geometry summary and its static parts."""
    pal = PALETTES[cfg.style]
    n = int(rng.integers(cfg.lanes[0], cfg.lanes[1] + 1))
    lw = cfg.lane_width_m
    travel_half = n * lw / 2
    lane_y = -travel_half + (np.arange(n) + 0.5) * lw
    n_forward = (n + 1) // 2
    lane_dir = np.where(np.arange(n) < n_forward, 1, -1)
    road_half = travel_half + BIKE_LANE + PARKING_LANE
    sw = (road_half + CURB_WIDTH, road_half + CURB_WIDTH + cfg.sidewalk_width_m)
    x0, x1 = street_extent(cfg)
    road_x0, road_x1 = x0 - 150.0, x1 + 150.0  # the asphalt runs on, so traffic never falls off
    # Crosswalks ahead of the ego's start (x = 0), where the cameras see them.
    n_cross = int(rng.integers(1, 3))
    crosswalk_x = sorted(rng.uniform(15, min(x1 - 20, 90), n_cross).round(1).tolist())
    if n_cross == 2 and crosswalk_x[1] - crosswalk_x[0] < 20:
        crosswalk_x = crosswalk_x[:1]
    street = Street(x0, x1, lw, lane_y, lane_dir, travel_half, road_half, sw, crosswalk_x,
                    ego_lane=n_forward - 1)  # the +x lane next to the centre line

    parts: list[Part] = []
    parts.append(Part(C.ROAD, tiled_quad(road_x0, road_x1, -road_half, road_half, 0.0, pal["road"]), "road"))
    parts.append(Part(C.LANE_MARKING, _markings(street, road_x0, road_x1, pal), "lane markings"))
    for side, label in ((-1, "right"), (1, "left")):
        lo, hi = sorted((side * road_half, side * sw[0]))
        parts.append(Part(C.CURB, tiled_box(x0, x1, lo, hi, 0.0, CURB_HEIGHT, pal["curb"]), f"curb {label}"))
        lo, hi = sorted((side * sw[0], side * sw[1]))
        parts.append(Part(C.SIDEWALK, tiled_box(x0, x1, lo, hi, 0.0, CURB_HEIGHT, jitter(rng, pal["sidewalk"], 0.03)),
                          f"sidewalk {label}"))
        lo, hi = sorted((side * sw[1], side * (sw[1] + 45.0)))
        parts.append(Part(C.TERRAIN, tiled_quad(x0, x1, lo, hi, 0.0, pal["terrain"]), f"terrain {label}"))
    # The asphalt beyond the street's ends is unlit void otherwise; close it with a ground plane.
    for side in (-1, 1):
        lo, hi = sorted((side * road_half, side * (sw[1] + 45.0)))
        parts.append(Part(C.TERRAIN, concat([tiled_quad(road_x0, x0, lo, hi, 0.0, pal["terrain"]),
                                             tiled_quad(x1, road_x1, lo, hi, 0.0, pal["terrain"])]), "terrain ends"))
    for side in (-1, 1):
        parts += _buildings(street, side, cfg, rng, pal)
        parts += _furniture(street, side, rng, pal)
    return street, parts


def _markings(s: Street, x0: float, x1: float, pal: dict) -> Mesh:
    """Centre double line, dashed lane dividers, solid edge and bike-lane lines, zebra crossings."""
    m: list[Mesh] = []

    def solid(y, color):
        m.append(tiled_quad(x0, x1, y - MARK_W / 2, y + MARK_W / 2, MARK_Z, color))

    def dashed(y, color, dash=3.0, gap=6.0):
        for xa in np.arange(x0, x1, dash + gap):
            m.append(quad(xa, xa + dash, y - MARK_W / 2, y + MARK_W / 2, MARK_Z, color))

    n_fwd = int((s.lane_dir > 0).sum())
    yc = -s.travel_half + n_fwd * s.lane_width  # between the two directions
    solid(yc - 0.12, pal["centre_line"])
    solid(yc + 0.12, pal["centre_line"])
    for k in range(1, s.num_lanes):
        y = -s.travel_half + k * s.lane_width
        if abs(y - yc) > 1e-6:
            dashed(y, pal["marking"])
    for side in (-1, 1):
        solid(side * s.travel_half, pal["marking"])
        dashed(side * (s.travel_half + BIKE_LANE), pal["marking"], dash=1.0, gap=1.0)
    for xc in s.crosswalk_x:  # zebra bars: long along the traffic, narrow across the road
        for y in np.arange(-s.road_half + 0.5, s.road_half - 0.5, 1.0):
            m.append(quad(xc - 1.5, xc + 1.5, y, y + 0.5, MARK_Z + 0.001, pal["marking"]))
    return concat(m)


def _buildings(s: Street, side: int, cfg: SceneConfig, rng, pal) -> list[Part]:
    """Buildings of varied footprint, height and colour along one side, with gaps between them."""
    parts = []
    x = s.x_min - rng.uniform(0, 10)
    front = s.sidewalk[1]
    while x < s.x_max:
        width = rng.uniform(8, 26)
        depth = rng.uniform(8, 18)
        height = rng.uniform(*cfg.building_height_m)
        setback = rng.uniform(0, 3) if rng.random() < 0.7 else rng.uniform(3, 8)
        y_near = front + setback
        col = pick(rng, pal["buildings"], 0.06)
        cx = x + width / 2
        yc = side * (y_near + depth / 2)
        meshes = [box((width, depth, height), (cx, yc, height / 2), col)]
        if rng.random() < 0.35:  # a narrower top storey, set back from the street
            h2 = rng.uniform(3, 8)
            meshes.append(box((width * 0.7, depth * 0.6, h2), (cx, yc + side * depth * 0.15, height + h2 / 2),
                              jitter(rng, col, 0.05)))
        parts.append(Part(C.BUILDING, concat(meshes), "building"))
        x += width + (rng.uniform(2, 8) if rng.random() < 0.5 else rng.uniform(0.0, 0.5))
    return parts


def _furniture(s: Street, side: int, rng, pal) -> list[Part]:
    """Trees, lamps and sign poles in slots along the curb side of the sidewalk."""
    parts = []
    y = side * (s.sidewalk[0] + 0.7)
    for xs in np.arange(s.x_min + 3, s.x_max - 3, 7.0):
        x = xs + rng.uniform(-1.0, 1.0)
        if any(abs(x - xc) < 3.5 for xc in s.crosswalk_x):
            continue  # keep crosswalk ends clear
        r = rng.random()
        if r < 0.4:
            trunk_h = rng.uniform(2.2, 3.2)
            crown = np.array([rng.uniform(1.2, 2.0), rng.uniform(1.2, 2.0), rng.uniform(1.3, 2.4)])
            mesh = concat([
                prism(0.15, trunk_h + 0.3, (x, y, CURB_HEIGHT), pal["trunk"], sides=6),
                sphere(crown, (x, y, CURB_HEIGHT + trunk_h + crown[2] * 0.8), pick(rng, pal["foliage"])),
            ])
            parts.append(Part(C.VEGETATION, mesh, "tree"))
        elif r < 0.62:
            h = rng.uniform(6.5, 8.5)
            arm = 1.6
            mesh = concat([
                prism(0.1, h, (x, y, CURB_HEIGHT), pal["pole"], sides=6),
                box((0.12, arm, 0.1), (x, y - side * arm / 2, CURB_HEIGHT + h - 0.05), pal["pole"]),
                box((0.5, 0.3, 0.15), (x, y - side * arm, CURB_HEIGHT + h - 0.15), pal["lamp"]),
            ])
            parts.append(Part(C.POLE, mesh, "street lamp"))
        elif r < 0.72:
            h = rng.uniform(2.5, 3.2)
            mesh = concat([
                prism(0.05, h, (x, y, CURB_HEIGHT), pal["pole"], sides=6),
                box((0.05, 0.6, 0.6), (x - 0.05, y, CURB_HEIGHT + h - 0.35),
                    [(0.1, 0.3, 0.7), (0.8, 0.1, 0.1), (0.95, 0.8, 0.1)][rng.integers(3)]),
            ])
            parts.append(Part(C.POLE, mesh, "sign pole"))
    return parts
