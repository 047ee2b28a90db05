"""Regions: named campus configurations, stored as TOML files (data, not code).

The packaged regions live in ``crowdpilot/sim/regions/*.toml``; a user adds one by dropping a TOML
file in a folder named by the ``CROWDPILOT_REGIONS`` environment variable (``:``-separated folders),
or by passing ``extra_dirs``. ``split`` says whether a region may be used for data (``train``) or only
for evaluation (``test``). A seed draws a concrete layout from a region's ranges
(see :mod:`crowdpilot.sim.campus`).
"""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path

from crowdpilot.config import from_mapping, require
from crowdpilot.errors import ConfigError, UnknownNameError

PACKAGED_DIR = Path(__file__).with_name("regions")
SPLITS = ("train", "test")
SURFACES = ("footpath", "street")
PATH_PATTERNS = ("asphalt", "slabs", "bricks", "gravel")

RGB = tuple[float, float, float]


def _rgb_ok(v: RGB) -> bool:
    return all(0.0 <= c <= 1.0 for c in v)


def _range_ok(r: tuple[float, float], lo: float, hi: float) -> bool:
    return lo <= r[0] <= r[1] <= hi


@dataclass(frozen=True)
class Layout:
    """Ranges a layout seed draws from (metres unless the name says otherwise)."""

    surface: str = "footpath"
    path_width_m: tuple[float, float] = (1.8, 2.4)
    max_curvature_per_m: float = 0.04
    straight_fraction: float = 0.4
    segment_length_m: tuple[float, float] = (5.0, 12.0)
    route_length_m: float = 32.0
    kerb_height_m: float = 0.0
    tree_spacing_m: float = 7.0
    post_spacing_m: float = 0.0
    wall_fraction: float = 0.3
    side_path_spacing_m: float = 0.0
    # share of those side paths that cross the route (drawn on both sides, as the corridor of a
    # crossing walker is): without them every crossing path has a walker on it, and a policy can
    # learn to name "crossing" from the paving instead of from the person
    crossing_fraction: float = 0.0

    def __post_init__(self) -> None:
        require(self.surface in SURFACES, "layout.surface", self.surface, f"one of {', '.join(SURFACES)}")
        require(_range_ok(self.path_width_m, 1.4, 8.0), "layout.path_width_m", self.path_width_m,
                "an increasing range within 1.4..8.0")
        require(0.0 <= self.max_curvature_per_m <= 0.12, "layout.max_curvature_per_m", self.max_curvature_per_m,
                "within 0..0.12 (a radius of at least 8.3 m)")
        require(0.0 <= self.straight_fraction <= 1.0, "layout.straight_fraction", self.straight_fraction, "within 0..1")
        require(_range_ok(self.segment_length_m, 1.0, 100.0), "layout.segment_length_m", self.segment_length_m,
                "an increasing range within 1..100")
        require(10.0 <= self.route_length_m <= 500.0, "layout.route_length_m", self.route_length_m, "within 10..500")
        require(0.0 <= self.kerb_height_m <= 0.3, "layout.kerb_height_m", self.kerb_height_m, "within 0..0.3")
        for name in ("tree_spacing_m", "post_spacing_m", "side_path_spacing_m"):
            v = getattr(self, name)
            require(v == 0.0 or v >= 1.0, f"layout.{name}", v, "0 (none) or at least 1.0")
        require(0.0 <= self.wall_fraction <= 1.0, "layout.wall_fraction", self.wall_fraction, "within 0..1")
        require(0.0 <= self.crossing_fraction <= 1.0, "layout.crossing_fraction", self.crossing_fraction,
                "within 0..1")


@dataclass(frozen=True)
class Appearance:
    """Colours (linear RGB in 0..1) and the paving pattern of the path."""

    path_pattern: str = "slabs"
    path_rgb: RGB = (0.62, 0.60, 0.56)
    path_rgb2: RGB = (0.50, 0.48, 0.45)
    centre_line_rgb: RGB | None = None
    grass_rgb: RGB = (0.30, 0.52, 0.24)
    grass_rgb2: RGB = (0.22, 0.42, 0.18)
    kerb_rgb: RGB = (0.70, 0.70, 0.68)
    wall_rgb: RGB = (0.66, 0.55, 0.45)
    window_rgb: RGB = (0.25, 0.30, 0.38)
    trunk_rgb: RGB = (0.35, 0.25, 0.15)
    crown_rgb: RGB = (0.18, 0.40, 0.16)
    post_rgb: RGB = (0.20, 0.20, 0.22)
    sky_rgb: RGB = (0.55, 0.70, 0.90)
    horizon_rgb: RGB = (0.85, 0.88, 0.92)

    def __post_init__(self) -> None:
        require(self.path_pattern in PATH_PATTERNS, "appearance.path_pattern", self.path_pattern,
                f"one of {', '.join(PATH_PATTERNS)}")
        for name in ("path_rgb", "path_rgb2", "grass_rgb", "grass_rgb2", "kerb_rgb", "wall_rgb", "window_rgb",
                     "trunk_rgb", "crown_rgb", "post_rgb", "sky_rgb", "horizon_rgb", "centre_line_rgb"):
            v = getattr(self, name)
            require(v is None or _rgb_ok(v), f"appearance.{name}", v, "three values within 0..1")


@dataclass(frozen=True)
class Lighting:
    """The sun: direction in degrees, intensities in 0..1."""

    azimuth_deg: float = 135.0
    elevation_deg: float = 55.0
    diffuse: float = 0.75
    ambient: float = 0.35

    def __post_init__(self) -> None:
        require(5.0 <= self.elevation_deg <= 90.0, "lighting.elevation_deg", self.elevation_deg, "within 5..90")
        require(0.0 <= self.diffuse <= 1.0, "lighting.diffuse", self.diffuse, "within 0..1")
        require(0.0 <= self.ambient <= 1.0, "lighting.ambient", self.ambient, "within 0..1")


# colours drawn with one gain per channel for the pair, so a pattern keeps its contrast
_COLOUR_PAIRS = (("path_rgb", "path_rgb2"), ("grass_rgb", "grass_rgb2"), ("centre_line_rgb",), ("kerb_rgb",),
                 ("wall_rgb",), ("window_rgb",), ("trunk_rgb",), ("crown_rgb",), ("post_rgb",),
                 ("sky_rgb", "horizon_rgb"))


@dataclass(frozen=True)
class Randomization:
    """Per-episode changes of a region's look (domain randomisation), drawn from the episode's seed;
    the layout's draw is not touched. Off unless a region file asks for it."""

    colour: float = 0.0  # each colour (or pair) times a gain per channel from U(1 - colour, 1 + colour)
    # the sun anywhere: azimuth 0..360, elevation 15..85 degrees, diffuse 0.45..0.9, ambient 0.25..0.55
    sun: bool = False

    def __post_init__(self) -> None:
        require(0.0 <= self.colour <= 0.9, "randomize.colour", self.colour, "within 0..0.9")

    @property
    def active(self) -> bool:
        return self.colour > 0 or self.sun

    def draw(self, appearance: Appearance, lighting: Lighting, rng) -> tuple[Appearance, Lighting]:
        """One episode's appearance and lighting."""
        changes = {}
        if self.colour > 0:
            for group in _COLOUR_PAIRS:
                gain = rng.uniform(1 - self.colour, 1 + self.colour, 3)
                for name in group:
                    rgb = getattr(appearance, name)
                    if rgb is not None:
                        changes[name] = tuple(float(min(max(c * g, 0.0), 1.0)) for c, g in zip(rgb, gain, strict=True))
        if self.sun:
            lighting = Lighting(azimuth_deg=float(rng.uniform(0, 360)), elevation_deg=float(rng.uniform(15, 85)),
                                diffuse=float(rng.uniform(0.45, 0.9)), ambient=float(rng.uniform(0.25, 0.55)))
        return replace(appearance, **changes), lighting


@dataclass(frozen=True)
class RegionConfig:
    """One named region of the campus."""

    name: str
    split: str
    description: str = ""
    layout: Layout = field(default_factory=Layout)
    appearance: Appearance = field(default_factory=Appearance)
    lighting: Lighting = field(default_factory=Lighting)
    randomize: Randomization = field(default_factory=Randomization)

    def episode_look(self, rng) -> RegionConfig:
        """This region with one episode's randomised appearance and lighting (itself when none)."""
        if not self.randomize.active:
            return self
        appearance, lighting = self.randomize.draw(self.appearance, self.lighting, rng)
        return replace(self, appearance=appearance, lighting=lighting)

    def __post_init__(self) -> None:
        require(self.split in SPLITS, "split", self.split, f"one of {', '.join(SPLITS)}")
        require(bool(self.name), "name", self.name, "a non-empty name")


def load_region_file(path: Path) -> RegionConfig:
    """Read and validate one region TOML file; errors name the file."""
    try:
        data = tomllib.loads(path.read_text())
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a UTF-8 text file, so not a TOML region") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    data.setdefault("name", path.stem)
    region = from_mapping(RegionConfig, data, source=str(path))
    if region.name != path.stem:
        raise ConfigError(f"{path}: name={region.name!r} differs from the file name {path.stem!r}")
    return region


def _search_dirs(extra_dirs: tuple[Path, ...]) -> tuple[Path, ...]:
    env = tuple(Path(p) for p in os.environ.get("CROWDPILOT_REGIONS", "").split(os.pathsep) if p)
    return (PACKAGED_DIR, *env, *extra_dirs)


@lru_cache(maxsize=8)
def _all_regions(dirs: tuple[Path, ...]) -> dict[str, RegionConfig]:
    regions: dict[str, RegionConfig] = {}
    for folder in dirs:
        if not folder.is_dir():
            raise ConfigError(f"{folder}: region folder does not exist")
        for path in sorted(folder.glob("*.toml")):
            regions[path.stem] = load_region_file(path)
    return regions


def all_regions(extra_dirs: tuple[Path, ...] = ()) -> dict[str, RegionConfig]:
    """Every known region by name; a user folder may override a packaged name."""
    return _all_regions(_search_dirs(tuple(extra_dirs)))


def get_region(name: str, extra_dirs: tuple[Path, ...] = ()) -> RegionConfig:
    regions = all_regions(extra_dirs)
    if name not in regions:
        raise UnknownNameError(f"unknown region {name!r} (known: {', '.join(sorted(regions))})")
    return regions[name]


def region_names(split: str | None = None, extra_dirs: tuple[Path, ...] = ()) -> list[str]:
    """Names of the regions of ``split`` ("train", "test") or all, sorted."""
    if split is not None and split not in SPLITS:
        raise UnknownNameError(f"unknown split {split!r} (known: {', '.join(SPLITS)})")
    return sorted(n for n, r in all_regions(extra_dirs).items() if split is None or r.split == split)
