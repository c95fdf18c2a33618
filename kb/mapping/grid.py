"""2D occupancy grids cut from an OctoMap, and ROS ``map_server`` files in and out.

Axis convention: the grid's cell ``cells[r, c]`` is the voxel column ``(x_min + c,
y_min + r)`` in octomap voxel indices (see :mod:`kb.mapping.octomap`), so row 0 is the *lowest*
y, as ROS stores ``nav_msgs/OccupancyGrid``; the PGM/PNG image is flipped, its first row
the highest y, as ``map_server`` reads it. Cell values: 100 occupied, 0 free, -1 unknown.

The rules (DESIGN.md, "Map extraction rules"):

- the grid covers the x-y extent of *all* leaves, free and occupied, at the finest
  resolution; its origin is ``[x_min, y_min, 0.0]`` metres;
- a leaf is occupied when its log-odds >= ``logodds(threshold)`` (octomap's
  ``isNodeOccupied``);
- over voxel layers ``first..last`` a cell is occupied if any leaf of those layers in its
  column is occupied, else free if any is free, else unknown. A leaf counts for every
  layer it spans, so a pruned coarse block is seen wherever it reaches, whatever its
  centre. The localization map is one layer; the navigation map the layers that
  intersect its height band.
"""

from __future__ import annotations

import io
import math
import re
import warnings
from dataclasses import dataclass

import numpy as np

from kb.compiled import kernel
from kb.errors import BadInput
from kb.mapping.octomap import OctoMap, occupancy_log_odds

#: Most cells a grid (extracted or uploaded) may have: 50 M, e.g. 7000 x 7000, 350 m a
#: side at 5 cm. Extraction needs at most 5 bytes a cell (the int8 grid, and an int32
#: difference array when the map has pruned blocks wider than 8 voxels), so a map from
#: a few far-apart leaves allocates at most ~250 MB and about a second; past the cap it
#: is refused instead.
MAX_GRID_CELLS = 50_000_000

#: The tolerance of layer arithmetic, in layers, so that 1.6 / 0.08 is layer 20.
LAYER_TOLERANCE = 1e-9

OCCUPIED, FREE, UNKNOWN = 100, 0, -1
#: map_server pixel values (``map_saver``'s): occupied black, free near-white, unknown grey.
OCCUPIED_PIXEL, FREE_PIXEL, UNKNOWN_PIXEL = 0, 254, 205
#: YAML thresholds. Both ROS 1 and nav2 compute ``occ = (255 - pixel) / 255`` (with
#: ``negate: 0``), i.e. 1.0, 0.0039 and 0.196 for our three pixels, and call a cell
#: occupied when ``occ > occupied_thresh``, free when ``occ < free_thresh``. 0.65 and 0.1
#: leave every pixel at least 0.09 away from both (the common free_thresh 0.196 would
#: put grey 205 within 0.0001 of it, and nav2's default 0.25 would make it free).
OCCUPIED_THRESH = 0.65
FREE_THRESH = 0.1


@dataclass(frozen=True)
class OccupancyGrid:
    """A 2D occupancy grid, as ROS's ``nav_msgs/OccupancyGrid`` holds it.

    Attributes
    ----------
    cells : ndarray of int8, shape (rows, cols)
        100 occupied, 0 free, -1 unknown; row 0 is the lowest y.
    resolution : float
        Cell edge, metres.
    origin : tuple of 3 float
        x, y (metres) of the lower-left corner of cell ``[0, 0]``, and yaw (radians).
    """

    cells: np.ndarray
    resolution: float
    origin: tuple[float, float, float]

    def __post_init__(self) -> None:
        cells = np.ascontiguousarray(self.cells, dtype=np.int8)
        if cells.ndim != 2:
            raise BadInput(f"grid cells must be a 2-D array, got shape {cells.shape}")
        resolution = _resolution(self.resolution)
        try:
            origin = tuple(float(value) for value in self.origin)
        except (TypeError, ValueError):
            raise BadInput(f"grid origin must be (x, y, yaw), got {self.origin!r}") from None
        if len(origin) != 3 or not all(math.isfinite(value) for value in origin):
            raise BadInput(f"grid origin must be 3 finite numbers (x, y, yaw), got {self.origin!r}")
        for name, value in (("cells", cells), ("resolution", resolution), ("origin", origin)):
            object.__setattr__(self, name, value)

    @property
    def rows(self) -> int:
        return int(self.cells.shape[0])

    @property
    def cols(self) -> int:
        return int(self.cells.shape[1])

    def counts(self) -> dict[str, int]:
        """Number of occupied, free and unknown cells."""
        occupied = int(np.count_nonzero(self.cells == OCCUPIED))
        free = int(np.count_nonzero(self.cells == FREE))
        return {"occupied": occupied, "free": free, "unknown": self.cells.size - occupied - free}


# --------------------------------------------------------------------------- layers

def _finite(name: str, value) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise BadInput(f"{name} must be a number of metres, got {value!r}") from None
    if not math.isfinite(number):
        raise BadInput(f"{name} must be a finite number of metres, got {value!r}")
    return number


def _resolution(value) -> float:
    resolution = _finite("resolution", value)
    if resolution <= 0:
        raise BadInput(f"resolution must be > 0 metres, got {value!r}")
    return resolution


def layer_index(z: float, resolution: float) -> int:
    """The voxel layer holding height ``z``: ``floor(z / resolution)``, within 1e-9 layer.

    Parameters
    ----------
    z : float
        Height in the octomap frame, metres; may be negative.
    resolution : float
        Voxel edge, metres.

    Raises
    ------
    BadInput
        ``z`` is not finite, or ``resolution`` is not a finite positive number.
    """
    z = _finite("height", z)
    return math.floor(z / _resolution(resolution) + LAYER_TOLERANCE)


def band_layers(min_z: float, max_z: float, resolution: float) -> tuple[int, int]:
    """First and last (inclusive) voxel layer intersecting the band ``[min_z, max_z)``.

    ``floor(min_z / res)`` through ``ceil(max_z / res) - 1``, within 1e-9 layer.

    Raises
    ------
    BadInput
        A bound is not finite, ``min_z >= max_z``, or the band is too thin to hold a layer.
    """
    min_z = _finite("min_z", min_z)
    max_z = _finite("max_z", max_z)
    resolution = _resolution(resolution)
    if not min_z < max_z:
        raise BadInput(f"min_z must be below max_z, got min_z={min_z!r}, max_z={max_z!r}")
    first = math.floor(min_z / resolution + LAYER_TOLERANCE)
    last = math.ceil(max_z / resolution - LAYER_TOLERANCE) - 1
    if last < first:
        raise BadInput(f"the band [{min_z!r}, {max_z!r}) m holds no whole voxel layer "
                       f"at resolution {resolution!r} m")
    return first, last


# --------------------------------------------------------------------------- maps

def project_layers(octomap: OctoMap, first_layer: int, last_layer: int,
                   threshold: float = 0.5) -> OccupancyGrid:
    """Project voxel layers ``first_layer..last_layer`` (inclusive) onto a 2D grid.

    A cell is occupied if any leaf reaching into those layers in its column is occupied,
    else free if any is free, else unknown (the "maximum occupancy in the column" rule).
    The grid covers all leaves of the map, whatever their height.

    Parameters
    ----------
    octomap : OctoMap
    first_layer, last_layer : int
        Voxel layers (z voxel indices), ``first_layer <= last_layer``.
    threshold : float
        Occupancy probability, strictly between 0 and 1.

    Raises
    ------
    BadInput
        Bad layers or threshold, a map without leaves, or a grid of more than
        :data:`MAX_GRID_CELLS` cells.
    """
    if not isinstance(octomap, OctoMap):
        raise BadInput(f"octomap must be an OctoMap, got {type(octomap).__name__}")
    for name, value in (("first_layer", first_layer), ("last_layer", last_layer)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise BadInput(f"{name} must be an integer voxel layer, got {value!r}")
    if first_layer > last_layer:
        raise BadInput(f"first_layer must not exceed last_layer, got {first_layer} > {last_layer}")
    occupied_log_odds = occupancy_log_odds(threshold)
    low, high = octomap.voxel_bounds()
    rows, cols = int(high[1] - low[1]), int(high[0] - low[0])
    if rows * cols > MAX_GRID_CELLS:
        raise BadInput(f"the map's grid would be {cols} x {rows} = {rows * cols} cells "
                       f"(its leaves span {cols * octomap.resolution:g} x "
                       f"{rows * octomap.resolution:g} m), more than the {MAX_GRID_CELLS} "
                       "this service makes", code="grid_too_large")

    # Layers beyond the key range select nothing; clipping keeps the int64 arithmetic safe.
    first = min(max(int(first_layer), -(1 << 20)), 1 << 20)
    last = min(max(int(last_layer), -(1 << 20)), 1 << 20)
    cells = np.full((rows, cols), UNKNOWN, np.int8)
    # Only maps with pruned blocks wider than _DIRECT_EDGE need the difference array;
    # one serves both passes.
    difference = None
    if (octomap.size > _DIRECT_EDGE).any():
        difference = np.zeros((rows + 1, cols + 1), np.int32)
    for occupied in (True, False):  # occupied first: free never overwrites it
        if _paint_columns(octomap.origin, octomap.size, octomap.log_odds, occupied_log_odds,
                          occupied, first, last, int(low[0]), int(low[1]), cells,
                          _NO_DIFFERENCE if difference is None else difference):
            _paint_covered(difference, cells, OCCUPIED if occupied else FREE)
            difference.fill(0)
    origin = (float(low[0] * octomap.resolution), float(low[1] * octomap.resolution), 0.0)
    return OccupancyGrid(cells, float(octomap.resolution), origin)


#: Leaves up to this edge (voxels) paint their cells one by one; larger ones go through
#: a 2D difference array, so a few huge pruned blocks cost four steps each, not their area.
_DIRECT_EDGE = 8
_NO_DIFFERENCE = np.zeros((1, 1), np.int32)  # stands in when no leaf is wider


@kernel
def _paint_columns(origin, size, log_odds, occupied_log_odds, occupied, first, last,
                   x_low, y_low, cells, difference):
    """Mark the columns of the occupied (or else the free) leaves that reach into layers
    ``first..last``: small leaves directly in ``cells`` (100 for occupied; 0 for free
    unless already 100), large ones as +1/-1 corners in ``difference``, shape
    ``(rows + 1, cols + 1)``. Returns whether any large leaf was added."""
    rows, cols = cells.shape
    mark = OCCUPIED if occupied else FREE
    large = False
    has_difference = difference.shape[0] == rows + 1 and difference.shape[1] == cols + 1
    for leaf in range(size.shape[0]):
        z = np.int64(origin[leaf, 2])
        edge = np.int64(size[leaf])
        if z > last or z + edge <= first or (log_odds[leaf] >= occupied_log_odds) != occupied:
            continue
        x0 = np.int64(origin[leaf, 0]) - x_low
        y0 = np.int64(origin[leaf, 1]) - y_low
        if x0 < 0 or y0 < 0 or x0 + edge > cols or y0 + edge > rows:
            continue  # cannot happen for a grid from voxel_bounds; never write outside
        if edge <= _DIRECT_EDGE or not has_difference:
            for r in range(y0, y0 + edge):
                for c in range(x0, x0 + edge):
                    if cells[r, c] != OCCUPIED:
                        cells[r, c] = mark
        else:
            large = True
            difference[y0, x0] += 1
            difference[y0 + edge, x0 + edge] += 1
            difference[y0, x0 + edge] -= 1
            difference[y0 + edge, x0] -= 1
    return large


@kernel
def _paint_covered(difference, cells, mark):
    """Sum ``difference`` up in place into how many squares cover each cell (a 2D prefix
    sum), and mark the covered cells that are not already occupied."""
    rows, cols = cells.shape
    for r in range(rows):
        along_row = 0
        for c in range(cols):
            along_row += difference[r, c]
            covering = along_row + (difference[r - 1, c] if r > 0 else 0)
            difference[r, c] = covering
            if covering > 0 and cells[r, c] != OCCUPIED:
                cells[r, c] = mark
    return 0


def localization_map(octomap: OctoMap, height: float, threshold: float = 0.5) -> OccupancyGrid:
    """The slice of the map at ``height``: voxel layer ``floor(height / resolution)``.

    Each cell takes the state of the leaf containing its voxel in that layer, unknown
    where there is none.

    Parameters
    ----------
    octomap : OctoMap
    height : float
        Height in the octomap frame, metres (the laser's height above the floor, plus the
        floor's height); may be negative.
    threshold : float
        Occupancy probability, strictly between 0 and 1.

    Raises
    ------
    BadInput
        ``height`` is not finite, bad threshold, or see :func:`project_layers`.
    """
    layer = layer_index(height, octomap.resolution)
    return project_layers(octomap, layer, layer, threshold)


def navigation_map(octomap: OctoMap, min_z: float, max_z: float,
                   threshold: float = 0.5) -> OccupancyGrid:
    """The projection of the height band ``[min_z, max_z)`` metres onto the floor.

    Takes the voxel layers that intersect the band (:func:`band_layers`): a cell is
    occupied if anything in that part of its column is, else free if anything there is
    free, else unknown.

    Raises
    ------
    BadInput
        A bound is not finite, ``min_z >= max_z``, bad threshold, or see
        :func:`project_layers`.
    """
    first, last = band_layers(min_z, max_z, octomap.resolution)
    return project_layers(octomap, first, last, threshold)


# --------------------------------------------------------------------------- files

def _pixels(grid: OccupancyGrid) -> np.ndarray:
    """The image of the grid: map_server pixels, first row the highest y."""
    cells = np.asarray(grid.cells)
    if cells.ndim != 2 or cells.size == 0:
        raise BadInput(f"grid cells must be a non-empty 2-D array, got shape {cells.shape}")
    known = (cells == OCCUPIED) | (cells == FREE) | (cells == UNKNOWN)
    if not known.all():
        raise BadInput(f"grid cells must be 100, 0 or -1, got {int(cells[~known][0])}")
    pixels = np.full(cells.shape, UNKNOWN_PIXEL, np.uint8)
    pixels[cells == OCCUPIED] = OCCUPIED_PIXEL
    pixels[cells == FREE] = FREE_PIXEL
    return np.ascontiguousarray(pixels[::-1])


def to_pgm(grid: OccupancyGrid) -> bytes:
    """The grid as a binary PGM (P5, maxval 255), as ``map_saver`` writes it."""
    pixels = _pixels(grid)
    header = (f"P5\n# CREATOR: roboearth {grid.resolution!r} m/pix\n"
              f"{pixels.shape[1]} {pixels.shape[0]}\n255\n").encode()
    return header + pixels.tobytes()


def to_png(grid: OccupancyGrid) -> bytes:
    """The grid as an 8-bit greyscale PNG with the same pixels as :func:`to_pgm`."""
    from PIL import Image

    out = io.BytesIO()
    Image.fromarray(_pixels(grid)).save(out, format="PNG")
    return out.getvalue()


#: Colour of a cell occupied only in the navigation map: an obstacle the laser cannot see.
HIDDEN_OBSTACLE_RGB = (217, 45, 32)


def difference_png(localization: OccupancyGrid, navigation: OccupancyGrid) -> tuple[bytes, int]:
    """The navigation map as a colour PNG with the cells only it has occupied in red, and
    how many there are: obstacles such as table tops that the laser's slice misses.

    Both grids must come from the same OctoMap (same shape, resolution and origin).

    Raises
    ------
    BadInput
        The grids do not cover the same cells.
    """
    if (localization.cells.shape != navigation.cells.shape or localization.resolution != navigation.resolution
            or tuple(localization.origin) != tuple(navigation.origin)):
        raise BadInput("the localization and navigation maps do not cover the same cells: "
                       f"{localization.cells.shape} at {localization.origin} vs "
                       f"{navigation.cells.shape} at {navigation.origin}")
    from PIL import Image

    grey = _pixels(navigation)
    rgb = np.repeat(grey[:, :, None], 3, axis=2)
    hidden = ((navigation.cells == OCCUPIED) & (localization.cells != OCCUPIED))[::-1]
    rgb[hidden] = HIDDEN_OBSTACLE_RGB
    out = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb), mode="RGB").save(out, format="PNG")
    return out.getvalue(), int(hidden.sum())


#: Colours of a map's changes against its predecessor, the same on every page and legend.
CHANGE_RGB = {
    "newly_occupied": (214, 39, 40),   # red
    "newly_free": (44, 160, 44),       # green
    "now_unknown": (31, 119, 180),     # blue
}


def map_changes(old: OccupancyGrid, new: OccupancyGrid) -> tuple[dict[str, int], bytes]:
    """What changed from ``old`` to ``new``: cells newly occupied, newly free, and changed
    to unknown, counted, and drawn as a colour PNG over the box around both grids (the
    new map in grey beneath, :data:`CHANGE_RGB` for the changes, first row the highest y).

    Cells outside a grid are unknown to it. Both grids must have one resolution and
    origins on a common cell lattice (maps of one environment's OctoMaps do).

    Raises
    ------
    BadInput
        The resolutions differ or the origins are not a whole number of cells apart.
    """
    if old.resolution != new.resolution:
        raise BadInput(f"the maps have different resolutions: {old.resolution} and {new.resolution} m")
    resolution = new.resolution
    offsets = []
    for grid in (old, new):
        cell = np.array(grid.origin[:2]) / resolution
        if not np.allclose(cell, np.round(cell), atol=1e-6):
            raise BadInput(f"map origin {grid.origin[:2]} is not on the {resolution} m cell lattice")
        offsets.append(np.round(cell).astype(np.int64))
    low = np.minimum(offsets[0], offsets[1])
    high = np.maximum(offsets[0] + [old.cols, old.rows], offsets[1] + [new.cols, new.rows])
    _check_pixels(int(high[0] - low[0]), int(high[1] - low[1]))
    shape = (int(high[1] - low[1]), int(high[0] - low[0]))
    before, after = np.full(shape, UNKNOWN, np.int8), np.full(shape, UNKNOWN, np.int8)
    for grid, offset, canvas in ((old, offsets[0], before), (new, offsets[1], after)):
        col, row = offset - low
        canvas[row:row + grid.rows, col:col + grid.cols] = grid.cells
    masks = {
        "newly_occupied": (after == OCCUPIED) & (before != OCCUPIED),
        "newly_free": (after == FREE) & (before != FREE),
        "now_unknown": (after == UNKNOWN) & (before != UNKNOWN),
    }
    from PIL import Image

    grey = np.full(shape, UNKNOWN_PIXEL, np.uint8)
    grey[after == OCCUPIED] = OCCUPIED_PIXEL
    grey[after == FREE] = FREE_PIXEL
    rgb = np.repeat((grey // 2 + 100)[:, :, None], 3, axis=2)  # faded: the changes stand out
    for name, mask in masks.items():
        rgb[mask] = CHANGE_RGB[name]
    out = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb[::-1]), mode="RGB").save(out, format="PNG")
    return {name: int(mask.sum()) for name, mask in masks.items()}, out.getvalue()


def to_yaml(grid: OccupancyGrid, image_name: str) -> bytes:
    """The ``map_server`` YAML for the grid's image ``image_name`` (a basename).

    Thresholds :data:`OCCUPIED_THRESH` and :data:`FREE_THRESH` make the pixels 0, 254,
    205 load as occupied, free, unknown in both ROS 1 and nav2 ``map_server``.

    Raises
    ------
    BadInput
        ``image_name`` is not a plain file name.
    """
    import yaml

    if (not isinstance(image_name, str) or not image_name or "/" in image_name
            or "\\" in image_name or re.search(r"[\x00-\x1f]", image_name)):
        raise BadInput(f"image_name must be a file name without directories, got {image_name!r}")
    x, y, yaw = (float(value) for value in grid.origin)
    document = {
        "image": image_name,
        "mode": "trinary",
        "resolution": float(grid.resolution),
        "origin": [x, y, yaw],
        "negate": 0,
        "occupied_thresh": OCCUPIED_THRESH,
        "free_thresh": FREE_THRESH,
    }
    return yaml.safe_dump(document, sort_keys=False, default_flow_style=None).encode()


def read_map_server(yaml_bytes: bytes, image_bytes: bytes) -> OccupancyGrid:
    """Read an uploaded ``map_server`` map (YAML and its PGM or PNG image), trinary mode.

    Pixels follow ROS 1 ``map_server``'s rule: the mean of the colour channels ``p``,
    ``occ = (255 - p) / 255`` (``p / 255`` with ``negate: 1``), occupied when
    ``occ > occupied_thresh``, free when ``occ < free_thresh``, else unknown.

    Raises
    ------
    BadInput
        The YAML is not a map_server map (missing or invalid key, mode other than
        trinary), the image is not a PGM (P5, maxval 255) or an 8-bit greyscale or RGB
        PNG, or it has more than :data:`MAX_GRID_CELLS` pixels.
    """
    import yaml

    try:
        document = yaml.load(bytes(yaml_bytes).decode("utf-8"), Loader=_map_yaml_loader())
    except (UnicodeDecodeError, yaml.YAMLError) as error:
        raise BadInput(f"map YAML does not parse: {_shown(error)}", code="bad_map") from None
    if not isinstance(document, dict):
        raise BadInput("map YAML must be a mapping of map_server keys", code="bad_map")
    if not isinstance(document.get("image"), str) or not document["image"]:
        raise BadInput("map YAML needs 'image', the image file name", code="bad_map")
    resolution = _yaml_number(document, "resolution")
    if resolution <= 0:
        raise BadInput(f"map YAML 'resolution' must be > 0 metres, got {resolution!r}",
                       code="bad_map")
    origin = document.get("origin")
    if not isinstance(origin, list) or len(origin) != 3:
        raise BadInput(f"map YAML 'origin' must be [x, y, yaw], got {_shown(origin)}", code="bad_map")
    origin = tuple(_yaml_number({"origin": value}, "origin") for value in origin)
    occupied_thresh = _yaml_number(document, "occupied_thresh")
    free_thresh = _yaml_number(document, "free_thresh")
    if not 0.0 <= free_thresh < occupied_thresh <= 1.0:
        raise BadInput("map YAML needs 0 <= free_thresh < occupied_thresh <= 1, got "
                       f"free_thresh={free_thresh!r}, occupied_thresh={occupied_thresh!r}",
                       code="bad_map")
    negate = document.get("negate", 0)
    if negate not in (0, 1) or isinstance(negate, float):
        raise BadInput(f"map YAML 'negate' must be 0 or 1, got {_shown(negate)}", code="bad_map")
    mode = document.get("mode", "trinary")
    if mode != "trinary":
        raise BadInput(f"map YAML 'mode' must be trinary, got {_shown(mode)}", code="bad_map")

    shade = _read_image(bytes(image_bytes))  # float64 mean of colour channels, 0..255
    occ = shade / 255.0 if negate else (255.0 - shade) / 255.0
    cells = np.full(shade.shape, UNKNOWN, np.int8)
    cells[occ > occupied_thresh] = OCCUPIED
    cells[occ < free_thresh] = FREE
    return OccupancyGrid(np.ascontiguousarray(cells[::-1]), resolution, origin)


def _yaml_number(document: dict, key: str) -> float:
    value = document.get(key)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise BadInput(f"map YAML '{key}' must be a finite number, got {_shown(value)}", code="bad_map")
    return float(value)


def _shown(value: object, limit: int = 80) -> str:
    """A value of an uploaded document, for an error message: never longer than ``limit``."""
    text = repr(value) if not isinstance(value, BaseException) else str(value)
    return text if len(text) <= limit else text[:limit] + "..."


def _map_yaml_loader():
    """PyYAML's safe loader without aliases: a map_server YAML needs none, and an alias
    bomb (a few hundred bytes naming each other) would expand without bound."""
    import yaml

    class MapYamlLoader(yaml.SafeLoader):
        def compose_node(self, parent, index):
            if self.check_event(yaml.events.AliasEvent):
                event = self.peek_event()
                raise yaml.composer.ComposerError(None, None, "aliases (*name) are not allowed in a map YAML",
                                                  event.start_mark)
            return super().compose_node(parent, index)

    return MapYamlLoader


def _check_pixels(width: int, height: int) -> None:
    if width <= 0 or height <= 0:
        raise BadInput(f"map image must have pixels, got {width} x {height}", code="bad_map")
    if width * height > MAX_GRID_CELLS:
        raise BadInput(f"map image is {width} x {height} = {width * height} pixels, more than "
                       f"the {MAX_GRID_CELLS} this service reads", code="grid_too_large")


_PGM_HEADER = re.compile(rb"P5(?:\s|#[^\n]*\n)+(\d+)(?:\s|#[^\n]*\n)+(\d+)"
                         rb"(?:\s|#[^\n]*\n)+(\d+)\s")


def _read_image(data: bytes) -> np.ndarray:
    """Pixel shades (mean of the colour channels, 0..255) of a PGM or PNG, first row at top."""
    if data.startswith(b"P5"):
        header = _PGM_HEADER.match(data)
        if not header:
            raise BadInput("map image is a PGM with an unreadable header", code="bad_map")
        width, height, maxval = (int(group) for group in header.groups())
        if maxval != 255:
            raise BadInput(f"map PGM must have maxval 255, got {maxval}", code="bad_map")
        _check_pixels(width, height)
        body = data[header.end():]
        if len(body) != width * height:
            raise BadInput(f"map PGM of {width} x {height} pixels holds {len(body)} pixel bytes",
                           code="bad_map")
        return np.frombuffer(body, np.uint8).reshape(height, width).astype(np.float64)
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        from PIL import Image

        try:
            with warnings.catch_warnings():
                # Pillow warns from 89 M pixels; our own, lower cap is checked just below.
                warnings.simplefilter("ignore", Image.DecompressionBombWarning)
                image = Image.open(io.BytesIO(data), formats=["PNG"])
            _check_pixels(*image.size)
            if image.mode not in ("L", "RGB"):
                raise BadInput(f"map PNG must be 8-bit greyscale or RGB, got mode {image.mode}",
                               code="bad_map")
            pixels = np.asarray(image, dtype=np.float64)
        except BadInput:
            raise
        except Image.DecompressionBombError as error:
            raise BadInput(f"map PNG has more pixels than the {MAX_GRID_CELLS} this service "
                           f"reads: {error}", code="grid_too_large") from None
        except (OSError, SyntaxError, ValueError) as error:
            raise BadInput(f"map PNG does not decode: {error}", code="bad_map") from None
        return pixels.mean(axis=2) if pixels.ndim == 3 else pixels
    raise BadInput("map image must be a binary PGM (P5) or a PNG", code="bad_map")
