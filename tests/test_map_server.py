"""map_server files: what ROS 1 and nav2 would load from ours, and reading uploaded maps.

The two loaders' pixel rules are written out here from their sources, not imported:

- ROS 1 ``map_server`` (``image_loader.cpp``, trinary): ``color_avg`` = mean of the
  channels, ``occ = (255 - color_avg) / 255`` (``color_avg`` inverted first when
  ``negate``); ``occ > occupied_thresh`` -> 100, ``occ < free_thresh`` -> 0, else -1;
  image row ``j`` becomes map row ``height - j - 1``.
- nav2 ``map_server`` (``map_io.cpp``, ``MapMode::Trinary``): ``shade`` = grey level in
  [0, 1], ``occ = negate ? shade : 1 - shade``; ``occupied_thresh < occ`` -> 100,
  ``occ < free_thresh`` -> 0, else -1; same row flip.
"""

from __future__ import annotations

import io
import re

import numpy as np
import pytest
import yaml
from PIL import Image

from kb.errors import BadInput
from kb.mapping.grid import OccupancyGrid, read_map_server, to_pgm, to_png, to_yaml
from tests.conftest import shared_file

MARGIN = 0.01


def parse_pgm(data: bytes) -> np.ndarray:
    match = re.match(rb"P5\s+(?:#[^\n]*\n\s*)*(\d+)\s+(\d+)\s+(\d+)\s", data)
    width, height, maxval = (int(value) for value in match.groups())
    assert maxval == 255
    pixels = np.frombuffer(data[match.end():], np.uint8)
    assert pixels.size == width * height
    return pixels.reshape(height, width)


def ros1_load(pixels: np.ndarray, meta: dict) -> tuple[np.ndarray, np.ndarray]:
    color_avg = pixels.astype(np.float64)
    if meta["negate"]:
        color_avg = 255 - color_avg
    occ = (255 - color_avg) / 255.0
    cells = np.full(pixels.shape, -1, np.int8)
    cells[occ > meta["occupied_thresh"]] = 100
    cells[occ < meta["free_thresh"]] = 0
    return cells[::-1], occ


def nav2_load(pixels: np.ndarray, meta: dict) -> tuple[np.ndarray, np.ndarray]:
    shade = pixels.astype(np.float64) / 255.0
    occ = shade if meta["negate"] else 1.0 - shade
    cells = np.full(pixels.shape, -1, np.int8)
    cells[meta["occupied_thresh"] < occ] = 100
    cells[occ < meta["free_thresh"]] = 0
    return cells[::-1], occ


def sample_grid() -> OccupancyGrid:
    rng = np.random.default_rng(7)
    cells = rng.choice(np.array([100, 0, -1], np.int8), size=(37, 53))
    cells[0, :] = 100  # lowest row: must end up as the image's last row
    return OccupancyGrid(cells, 0.05, (-1.25, 3.5, 0.0))


@pytest.mark.parametrize("image_format", ["pgm", "png"])
@pytest.mark.parametrize("load", [ros1_load, nav2_load], ids=["ros1", "nav2"])
def test_map_server_loads_our_files_back_cell_for_cell_with_margin(image_format, load):
    grid = sample_grid()
    if image_format == "pgm":
        pixels = parse_pgm(to_pgm(grid))
    else:
        image = Image.open(io.BytesIO(to_png(grid)))
        assert image.mode == "L"
        pixels = np.asarray(image)
    assert (pixels[-1] == 0).all()
    meta = yaml.safe_load(to_yaml(grid, f"map.{image_format}"))
    cells, occ = load(pixels, meta)
    np.testing.assert_array_equal(cells, grid.cells)
    assert np.abs(occ - meta["occupied_thresh"]).min() >= MARGIN
    assert np.abs(occ - meta["free_thresh"]).min() >= MARGIN


def test_yaml_has_the_map_server_keys():
    meta = yaml.safe_load(to_yaml(sample_grid(), "map.pgm"))
    # 0.65 and 0.1: pixel 0 (occ 1.0) above the first, 254 (occ 0.004) below the second,
    # 205 (occ 0.196) between them, each with a margin, for ROS 1's > / < and nav2's alike.
    assert meta == {"image": "map.pgm", "mode": "trinary", "resolution": 0.05,
                    "origin": [-1.25, 3.5, 0.0], "negate": 0,
                    "occupied_thresh": 0.65, "free_thresh": 0.1}
    for pixel in (0, 254, 205):  # our pixels, against both thresholds
        occ = (255 - pixel) / 255
        assert abs(occ - meta["occupied_thresh"]) >= MARGIN
        assert abs(occ - meta["free_thresh"]) >= MARGIN


def test_pixels_are_map_savers():
    grid = OccupancyGrid(np.array([[100, 0, -1]], np.int8), 0.1, (0.0, 0.0, 0.0))
    assert parse_pgm(to_pgm(grid)).tolist() == [[0, 254, 205]]


@pytest.mark.parametrize("name", ["", "dir/map.pgm", "..\\map.pgm", "a\nb.pgm", None])
def test_yaml_image_name_is_a_basename(name):
    with pytest.raises(BadInput, match="image_name"):
        to_yaml(sample_grid(), name)


def test_writers_refuse_non_trinary_cells():
    with pytest.raises(BadInput, match="100, 0 or -1"):
        to_pgm(OccupancyGrid(np.array([[50]], np.int8), 0.1, (0.0, 0.0, 0.0)))


# --------------------------------------------------------------------------- reading


@pytest.mark.parametrize("image_format", ["pgm", "png"])
def test_our_files_read_back(image_format):
    grid = sample_grid()
    image = to_pgm(grid) if image_format == "pgm" else to_png(grid)
    again = read_map_server(to_yaml(grid, f"map.{image_format}"), image)
    np.testing.assert_array_equal(again.cells, grid.cells)
    assert again.origin == grid.origin and again.resolution == grid.resolution


def test_reads_the_turtlebot3_map_saver_map():
    meta = shared_file("maps/turtlebot3_world_nav2/map.yaml").read_bytes()
    pgm = shared_file("maps/turtlebot3_world_nav2/map.pgm").read_bytes()
    grid = read_map_server(meta, pgm)
    assert grid.cells.shape == (384, 384)
    assert grid.origin == (-10.0, -10.0, 0.0) and grid.resolution == 0.05
    expected, _ = ros1_load(parse_pgm(pgm), yaml.safe_load(meta))
    np.testing.assert_array_equal(grid.cells, expected)
    counts = grid.counts()
    assert min(counts.values()) > 0


@pytest.mark.parametrize("folder", ["ros1_map_server_test", "nav2_map_server_test"])
def test_reads_the_map_server_test_maps(folder):
    meta = shared_file(f"maps/{folder}/testmap.yaml").read_bytes()
    png = shared_file(f"maps/{folder}/testmap.png").read_bytes()
    grid = read_map_server(meta, png)
    assert grid.cells.shape == (10, 10) and grid.origin == (2.0, 3.0, 1.0)
    pixels = np.asarray(Image.open(io.BytesIO(png)), np.float64).mean(axis=2)
    expected, _ = ros1_load(pixels, yaml.safe_load(meta))
    np.testing.assert_array_equal(grid.cells, expected)


def test_reads_negate():
    meta = shared_file("maps/ros1_map_server_test/testmap2.yaml").read_bytes()
    png = shared_file("maps/ros1_map_server_test/testmap2.png").read_bytes()
    grid = read_map_server(meta, png)
    pixels = np.asarray(Image.open(io.BytesIO(png)), np.float64).mean(axis=2)
    expected, _ = ros1_load(pixels, yaml.safe_load(meta))
    np.testing.assert_array_equal(grid.cells, expected)


GOOD_YAML = (b"image: map.pgm\nresolution: 0.05\norigin: [0.0, 0.0, 0.0]\nnegate: 0\n"
             b"occupied_thresh: 0.65\nfree_thresh: 0.196\n")
GOOD_PGM = b"P5\n2 1\n255\n\x00\xfe"


def test_good_upload_reads():
    assert read_map_server(GOOD_YAML, GOOD_PGM).cells.tolist() == [[100, 0]]


@pytest.mark.parametrize(("text", "message"), [
    (b"[1, 2]", "mapping"),
    (b"image: [\n", "does not parse"),
    (GOOD_YAML.replace(b"image: map.pgm\n", b""), "image"),
    (GOOD_YAML.replace(b"0.05", b"-0.05"), "resolution"),
    (GOOD_YAML.replace(b"0.05", b".nan"), "resolution"),
    (GOOD_YAML.replace(b"[0.0, 0.0, 0.0]", b"[0.0, 0.0]"), "origin"),
    (GOOD_YAML.replace(b"[0.0, 0.0, 0.0]", b"[0.0, .inf, 0.0]"), "origin"),
    (GOOD_YAML.replace(b"occupied_thresh: 0.65", b"occupied_thresh: 0.1"), "free_thresh <"),
    (GOOD_YAML.replace(b"free_thresh: 0.196", b"free_thresh: yes"), "free_thresh"),
    (GOOD_YAML.replace(b"negate: 0", b"negate: 2"), "negate"),
    (GOOD_YAML + b"mode: scale\n", "trinary"),
    (b"\xff\xfe", "does not parse"),
])
def test_bad_yaml(text, message):
    with pytest.raises(BadInput, match=message):
        read_map_server(text, GOOD_PGM)


@pytest.mark.parametrize(("image", "message"), [
    (b"GIF89a", "PGM"),
    (b"P5\n2 1\n65535\n\x00\x00\x00\x00", "maxval"),
    (b"P5\n2 1\n255\n\x00", "holds 1 pixel bytes"),
    (b"P5\n2 1\n255\n\x00\x00\x00", "holds 3 pixel bytes"),
    (b"P5\n0 1\n255\n", "pixels"),
    (b"P5\nx y\n255\n", "header"),
    (b"P5\n100000 100000\n255\n\x00", "more than"),
    (b"\x89PNG\r\n\x1a\n" + b"\x00" * 20, "PNG"),
])
def test_bad_image(image, message):
    with pytest.raises(BadInput, match=message):
        read_map_server(GOOD_YAML, image)


def test_png_modes_and_sizes_are_checked():
    out = io.BytesIO()
    Image.new("P", (4, 4)).save(out, format="PNG")
    with pytest.raises(BadInput, match="mode P"):
        read_map_server(GOOD_YAML, out.getvalue())
    out = io.BytesIO()
    Image.new("1", (10000, 10000)).save(out, format="PNG")  # small file, 100 M pixels
    with pytest.raises(BadInput, match="more than"):
        read_map_server(GOOD_YAML, out.getvalue())


def test_an_alias_bomb_or_a_huge_value_in_an_uploaded_yaml_is_refused_briefly():
    bomb = (b"a: &a [x, x, x, x, x, x, x, x, x]\nb: &b [*a, *a, *a, *a, *a, *a, *a, *a, *a]\n"
            b"c: &c [*b, *b, *b, *b, *b, *b, *b, *b, *b]\nimage: m.pgm\nresolution: 0.05\norigin: [*c, 0, 0]\n")
    with pytest.raises(BadInput) as caught:
        read_map_server(bomb, b"P5 1 1 255 \x00")
    assert "aliases" in caught.value.message and len(caught.value.message) < 300
    huge = b"image: m.pgm\nresolution: 0.05\norigin: [" + b", ".join([b"1"] * 100_000) + b"]\n"
    with pytest.raises(BadInput) as caught:
        read_map_server(huge, b"P5 1 1 255 \x00")
    assert "origin" in caught.value.message and len(caught.value.message) < 300
