"""Mutated real OctoMaps: the decoder and the map cutters raise BadInput or succeed, quickly.

Never another exception, never a crash of the process (the kernels check every index
themselves), never more than a bounded time per file. Kept short (a few hundred files,
well under a minute) so that it runs in every CI build.
"""

from __future__ import annotations

import functools
import time

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from kb.errors import BadInput
from kb.mapping.grid import localization_map, navigation_map
from kb.mapping.octomap import read_octomap
from tests.conftest import shared_file

SEEDS = ["wkentaro_test.bt", "simple_legacy_2010.bt", "velma_map.bt", "velma_map.ot",
         "orbslam2_octomap.ot"]
# The worst a mutated file can do is a grid at MAX_GRID_CELLS: both maps then take
# about a second on a developer machine; the bound leaves room for a loaded CI runner.
SECONDS_PER_FILE = 5.0


@functools.lru_cache(maxsize=None)
def seed(name: str) -> bytes:
    # Not a fixture: hypothesis would print megabytes of it with every failing example.
    return shared_file(f"octomaps/{name}").read_bytes()


def setup_module() -> None:
    # Compile (or load) the kernels outside the clock.
    localization_map(read_octomap(seed("velma_map.ot")), 0.3)


@st.composite
def mutations(draw):
    """A seed name and a list of edits; positions favour the header's first 200 bytes."""
    name = draw(st.sampled_from(SEEDS))
    edits = draw(st.lists(st.tuples(
        st.sampled_from(["flip", "set", "truncate", "insert", "delete", "replace_body"]),
        st.one_of(st.integers(0, 200), st.floats(0.0, 1.0)),
        st.binary(min_size=1, max_size=16),
        st.integers(0, 7),
    ), min_size=1, max_size=4))
    return name, edits


def mutate(data: bytes, edits) -> bytes:
    data = bytearray(data)
    for operation, where, payload, bit in edits:
        pos = where if isinstance(where, int) else int(where * len(data))
        pos = min(pos, len(data))
        if operation == "flip" and pos < len(data):
            data[pos] ^= 1 << bit
        elif operation == "set" and pos < len(data):
            data[pos] = payload[0]
        elif operation == "truncate":
            del data[pos:]
        elif operation == "insert":
            data[pos:pos] = payload
        elif operation == "delete":
            del data[pos:pos + len(payload)]
        elif operation == "replace_body":
            header_end = data.find(b"data\n")
            start = header_end + 5 if header_end >= 0 else 0
            data[start:] = payload * (1 + bit * 64)
    return bytes(data)


@settings(max_examples=1500, deadline=None, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(case=mutations())
def test_mutated_files_raise_only_bad_input_in_bounded_time(case):
    name, edits = case
    data = mutate(seed(name), edits)
    started = time.perf_counter()
    try:
        octomap = read_octomap(data)
    except BadInput:
        pass
    else:
        try:
            localization_map(octomap, 0.3)
            navigation_map(octomap, 0.05, 1.5)
        except BadInput:
            pass
    assert time.perf_counter() - started < SECONDS_PER_FILE


@settings(max_examples=500, deadline=None, database=None)
@given(body=st.binary(max_size=64), size=st.integers(0, 40), tree_id=st.sampled_from(
    ["OcTree", "ColorOcTree", "OcTreeStamped"]), binary=st.booleans())
def test_random_node_streams(body, size, tree_id, binary):
    header = b"# Octomap OcTree binary file\n" if binary else b"# Octomap OcTree file\n"
    data = header + f"id {tree_id}\nsize {size}\nres 0.1\ndata\n".encode() + body
    try:
        octomap = read_octomap(data)
    except BadInput:
        return
    assert octomap.leaf_count <= size
