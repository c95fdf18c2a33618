"""The boxes a 3D view draws of a map: its OctoMap's voxels, cut to a budget, gzipped.

An OctoMap revision is drawn from its own file; a generated 2D map from the revision it
was cut from, with the slab of heights it covers (the laser's voxel layer for a
localization map, the body's band for a navigation map). Answers are content-addressed
(the OctoMap's sha256 and the cut's parameters), so they are cached and never go stale.
"""

from __future__ import annotations

import gzip
import hashlib
import threading
from collections import OrderedDict
from dataclasses import dataclass

from kb.errors import BadInput, NotFound
from kb.knowledge import KnowledgeBase
from kb.mapping.voxels import encode_voxels, voxel_cut
from kb.service.maps import MapRecord, read_map
from kb.service.requests import map_service

#: Occupied boxes a view asks for first when it names no budget.
DEFAULT_BOXES = 30_000

#: gzip level of the answers: level 1 is within 3 % of level 6's size on fr_campus.bt
#: (1.16 against 1.12 MB at 400,000 boxes) in a seventh of the time (74 against 543 ms).
GZIP_LEVEL = 1


@dataclass(frozen=True)
class VoxelAnswer:
    gzipped: bytes
    etag: str
    boxes: int
    depth: int


def octomap_record_of(knowledge_base: KnowledgeBase, record: MapRecord) -> MapRecord:
    """The OctoMap revision a map is drawn from: itself, or the one it was derived from.

    Raises
    ------
    NotFound
        The map is not an OctoMap and was derived from none (an uploaded 2D map, a
        semantic map).
    """
    if record.kind == "octomap":
        return record
    for source in record.derived_from:
        source_id = knowledge_base.uid_of(source, "maps")
        if source_id is not None:
            source_record = read_map(knowledge_base, source_id)
            if source_record.kind == "octomap":
                return source_record
    raise NotFound(f"map {record.id} ({record.kind}) has no OctoMap to draw in 3D")


class VoxelViews:
    """The knowledge base's cache of voxel answers (the last few, by content)."""

    def __init__(self, knowledge_base: KnowledgeBase) -> None:
        self.kb = knowledge_base
        self._answers: OrderedDict[str, VoxelAnswer] = OrderedDict()
        self._lock = threading.Lock()

    def answer(self, map_id: str, max_boxes: object = None, free: bool = False) -> VoxelAnswer:
        """The gzipped boxes of map ``map_id``'s OctoMap (see :mod:`kb.mapping.voxels`).

        Raises
        ------
        NotFound
            No such map, or it has no OctoMap.
        BadInput
            ``max_boxes`` is not a whole number in range.
        """
        try:
            budget = DEFAULT_BOXES if max_boxes in (None, "") else int(max_boxes)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            raise BadInput(f"max_boxes must be a whole number, got {max_boxes!r}",
                           code="bad_max_boxes") from None
        source = octomap_record_of(self.kb, read_map(self.kb, map_id))
        service = map_service(self.kb)
        threshold = self.kb.settings.occupancy_threshold
        sha = source.files["ot" if "ot" in source.files else "bt"].sha256
        key = hashlib.sha256(f"{sha} {budget} {free} {threshold!r}".encode()).hexdigest()[:32]
        with self._lock:
            if key in self._answers:
                self._answers.move_to_end(key)
                return self._answers[key]
        cut = voxel_cut(service.octomap(source), budget, free=free, threshold=threshold)
        answer = VoxelAnswer(gzip.compress(encode_voxels(cut), compresslevel=GZIP_LEVEL, mtime=0), key,
                             cut.boxes.shape[0], cut.depth)
        with self._lock:
            self._answers[key] = answer
            while len(self._answers) > 8:
                self._answers.popitem(last=False)
        return answer


def voxel_views(knowledge_base: KnowledgeBase) -> VoxelViews:
    return knowledge_base.component(VoxelViews)
