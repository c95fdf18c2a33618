"""A robot's description read into its model, and what the service derives from it.

A robot describes itself once, as URDF or SRDL (RDF/XML or Turtle, recognised from the
content, since KnowRob ships ``.owl.in`` files). :func:`read_robot_description` makes the
validated :class:`~kb.robot.model.RobotModel`; :func:`robot_info` its base laser and
bounding box at a joint state. Nothing here touches the store.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from kb.errors import BadInput, PayloadTooLarge
from kb.robot import kinematics
from kb.robot.limits import DescriptionLimits, check_chain_cost
from kb.robot.model import RobotModel
from kb.robot.srdl import model_from_srdl, parse_srdl
from kb.robot.urdf import read_urdf
from kb.settings import Settings

__all__ = ["LaserInfo", "RobotInfo", "checked_description", "description_format",
           "document_base_iri", "read_robot_description", "robot_info"]


@dataclass(frozen=True)
class LaserInfo:
    """The base laser: its URDF link name, its IRI in the robot's SRDL, its height (m)."""

    link: str
    iri: str
    height: float


@dataclass(frozen=True)
class RobotInfo:
    """What the service derives from a robot's description at one joint state.

    ``bounding_box_min``/``max`` are in the root link's frame, metres.
    """

    robot: str
    laser: LaserInfo
    bounding_box_min: tuple[float, float, float]
    bounding_box_max: tuple[float, float, float]
    warnings: list[str] = field(default_factory=list)

    def to_json(self) -> dict:
        """DESIGN.md's ``robot-info --json`` object."""
        return {"robot": self.robot,
                "laser": {"link": self.laser.link, "iri": self.laser.iri, "height": self.laser.height},
                "bounding_box": {"min": list(self.bounding_box_min), "max": list(self.bounding_box_max)}}


# -- reading ------------------------------------------------------------------------------

_XML_PROLOGUE = re.compile(rb"<\?.*?\?>|<!--.*?-->|<!DOCTYPE[^\[>]*(?:\[.*?\])?\s*>|\s+", re.DOTALL)
_FIRST_ELEMENT = re.compile(rb"<([A-Za-z_][\w:.-]*)")
#: Turtle that starts with a full IRI (``<http://…> a …``): no XML name holds "://" or "urn:".
_TURTLE_IRI_FIRST = re.compile(rb"<(?:[A-Za-z][A-Za-z0-9+.-]*://|urn:)[^<>\s]*>")


def description_format(data: bytes) -> str:
    """``urdf``, ``xml`` (RDF/XML) or ``turtle``, from the content (KnowRob ships ``.owl.in``)."""
    head = data[:1 << 20].lstrip(b"\xef\xbb\xbf").lstrip()
    if not head.startswith(b"<") or _TURTLE_IRI_FIRST.match(head):
        return "turtle"
    position = 0
    while True:
        match = _XML_PROLOGUE.match(head, position)
        if not match or match.end() == position:
            break
        position = match.end()
    element = _FIRST_ELEMENT.match(head, position)
    if element is None:
        raise BadInput("the description is neither XML with a root element nor Turtle",
                       code="bad_description")
    name = element.group(1).decode("ascii")
    if name == "robot":
        return "urdf"
    if name.split(":")[-1] == "RDF" or b"http://www.w3.org/1999/02/22-rdf-syntax-ns#" in head:
        return "xml"
    raise BadInput(f"an XML document with root element <{name}> is neither a URDF (<robot>) "
                   "nor RDF/XML (<rdf:RDF>)", code="bad_description")


def checked_description(data: bytes, max_bytes: int | None) -> bytes:
    """An uploaded description's bytes, checked at the door.

    Raises
    ------
    BadInput
        ``data`` is not bytes.
    PayloadTooLarge
        It is larger than ``max_bytes`` (default: the ``max_upload_bytes`` setting's default).
    """
    limit = max_bytes if max_bytes is not None else Settings.load(environ={}).max_upload_bytes
    if not isinstance(data, (bytes, bytearray)):
        raise BadInput("the description must be bytes", code="bad_description")
    if len(data) > limit:
        raise PayloadTooLarge(f"the description has {len(data)} bytes; the limit is {limit}")
    return bytes(data)


def document_base_iri(filename: str | None, default_stem: str) -> str:
    """KnowRob's base for a document that has none: ``http://knowrob.org/kb/STEM.owl``,
    STEM from the file's name (never the service's own base, which uploads may not use)."""
    name = (filename or "").replace("\\", "/").rsplit("/", 1)[-1]
    stem = re.sub(r"[^A-Za-z0-9_.-]", "_", name.split(".")[0])
    return f"http://knowrob.org/kb/{stem or default_stem}.owl"


def read_robot_description(data: bytes, filename: str | None = None, *, base_iri: str | None = None,
                           source: Path | None = None,
                           package_paths: Mapping[str, Path] | None = None,
                           max_bytes: int | None = None,
                           limits: DescriptionLimits | None = None) -> RobotModel:
    """Read a URDF or an SRDL (RDF/XML or Turtle) into a validated robot model with its SRDL.

    Parameters
    ----------
    data:
        The description's bytes (untrusted).
    filename:
        Its name, if any: only used to name the SRDL base IRI when the document has none.
    base_iri:
        For a URDF: the namespace of its SRDL individuals; for an SRDL: the base of its
        relative IRIs.
    source, package_paths:
        Where a URDF was read from and ``package://`` folders, to find mesh files
        (command line only; an upload never touches the file system).
    max_bytes:
        Largest accepted description (default: the ``max_upload_bytes`` setting's default).
    limits:
        What else it may cost (:mod:`kb.robot.limits`; the settings' defaults if ``None``).

    Raises
    ------
    PayloadTooLarge
        ``data`` is larger than ``max_bytes``, or passes one of ``limits``.
    BadInput
        It cannot be read, declares unsafe XML entities, or is not one valid robot.
    """
    data = checked_description(data, max_bytes)
    limits = limits or DescriptionLimits.from_settings()
    kind = description_format(data)
    if kind == "urdf":
        model = read_urdf(data, source=source, package_paths=package_paths, base_iri=base_iri,
                          limits=limits)
    else:
        triples, warnings = parse_srdl(data, kind, base_iri=base_iri or document_base_iri(filename, "robot"),
                                       max_bytes=len(data), limits=limits)
        model = model_from_srdl(triples, warnings=warnings, limits=limits)
    # Before anything walks the chains (the kinematics, the reasoner): their cost grows
    # with links x chain depth.
    check_chain_cost(model.srdl, limits)
    return model


def robot_info(model: RobotModel, *, laser: str | None = None,
               joint_positions: Mapping[str, float] | None = None) -> RobotInfo:
    """The base laser and the bounding box of ``model`` at ``joint_positions`` (others at 0).

    Parameters
    ----------
    laser:
        The laser's link name or IRI; chosen by :func:`kb.robot.kinematics.choose_base_laser` if omitted.
    joint_positions:
        Joint name -> position (radians or metres).

    Raises
    ------
    BadInput
        No base laser, ambiguous candidates (with their heights), an unknown laser or
        joint, a position outside the joint's limits, a joint without a pose on the chain.
    """
    positions = kinematics.joint_positions(model, joint_positions)
    warnings = list(model.warnings)
    if laser is not None:
        link = kinematics.find_link(model, str(laser))
        height = float(kinematics.link_pose(model, link, positions)[2, 3])
    else:
        choice = kinematics.choose_base_laser(model, positions)
        link, height = choice.link, choice.height
        warnings.extend(choice.warnings)
    box = kinematics.bounding_box(model, positions)
    if box.unknown:
        warnings.append(f"{len(box.unknown)} link(s) have collision geometry of unknown extent "
                        f"({', '.join(box.unknown[:5])}{', ...' if len(box.unknown) > 5 else ''}); "
                        "the bounding box counts only their frames")
    return RobotInfo(model.robot_iri, LaserInfo(link, model.links[link].iri or "", round(height, 9)),
                     tuple(round(v, 9) for v in box.minimum), tuple(round(v, 9) for v in box.maximum),
                     warnings)
