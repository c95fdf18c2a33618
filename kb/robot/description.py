"""A robot's description read into its model, and what the service derives from it.

A robot describes itself once, as URDF or SRDL (RDF/XML or Turtle, recognised from the
content, since KnowRob ships ``.owl.in`` files). :func:`read_robot_description` makes the
validated :class:`~kb.robot.model.RobotModel`; :func:`robot_info` its base laser and
bounding box at a joint state. Nothing here touches the store.
"""

from __future__ import annotations

import re
import tempfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from kb.errors import BadInput, PayloadTooLarge
from kb.robot import kinematics
from kb.robot.limits import DescriptionLimits, check_chain_cost
from kb.robot.model import RobotModel
from kb.robot.packages import PackageLimits, PackageTree, extract_package_zip, is_zip
from kb.robot.srdl import model_from_srdl, parse_srdl
from kb.robot.urdf import find_mesh, read_urdf
from kb.robot.xacro_expansion import expand_xacro, is_xacro
from kb.settings import Settings

__all__ = ["LaserInfo", "RobotInfo", "checked_description", "description_format",
           "document_base_iri", "read_robot_description", "read_description_tree", "robot_info",
           "enclosing_package"]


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
    #: Every link the base laser choice considered, with why it was taken or left.
    laser_candidates: tuple[kinematics.LaserCandidate, ...] = ()

    def to_json(self) -> dict:
        """DESIGN.md's ``robot-info --json`` object."""
        return {"robot": self.robot,
                "laser": {"link": self.laser.link, "iri": self.laser.iri, "height": self.laser.height},
                "bounding_box": {"min": list(self.bounding_box_min), "max": list(self.bounding_box_max)}}

    def notes_json(self) -> dict:
        """What the choice considered and what reading noted: ``laser_candidates``, ``warnings``."""
        return {"laser_candidates": [candidate.to_json() for candidate in self.laser_candidates],
                "warnings": list(self.warnings)}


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
                           max_bytes: int | None = None, top_file: str | None = None,
                           xacro_arguments: Mapping[str, str] | None = None,
                           limits: PackageLimits | None = None,
                           description_limits: DescriptionLimits | None = None) -> RobotModel:
    """Read a URDF, a xacro, a ZIP of description packages or an SRDL (RDF/XML or Turtle)
    into a validated robot model with its SRDL.

    Parameters
    ----------
    data:
        The description's bytes (untrusted).
    filename:
        Its name, if any: names the SRDL base IRI when the document has none, and a name
        ending ``.xacro`` marks a xacro file.
    base_iri:
        For a URDF: the namespace of its SRDL individuals; for an SRDL: the base of its
        relative IRIs.
    source, package_paths:
        Where a URDF or xacro was read from and ``package://`` / ``$(find)`` folders
        (command line only; an upload never touches the file system outside its own ZIP).
    max_bytes:
        Largest accepted description, and largest expanded xacro (default: the
        ``max_upload_bytes`` setting's default).
    top_file, xacro_arguments, limits:
        For a ZIP: the path of the top file inside it, the xacro ``name:=value``
        arguments, and the caps on the ZIP (:class:`~kb.robot.packages.PackageLimits`).
    description_limits:
        What the description may cost once read (:mod:`kb.robot.limits`: XML depth,
        triples, links, joints, the chain; the settings' defaults if ``None``).

    Raises
    ------
    PayloadTooLarge
        ``data`` is larger than ``max_bytes``, a ZIP passes a cap, or the description
        passes one of ``description_limits`` (each named).
    BadInput
        It cannot be read, declares unsafe XML entities, a xacro or ZIP is refused (the
        message names the include, the substitution or the cap), or it is not one valid robot.
    """
    data = checked_description(data, max_bytes)
    bounds = description_limits or DescriptionLimits.from_settings()
    limit = len(data) if max_bytes is None else max_bytes
    if is_zip(data):
        with tempfile.TemporaryDirectory(prefix="roboearth-package-") as folder:
            tree = extract_package_zip(data, Path(folder), limits or PackageLimits())
            return read_description_tree(tree, top_file, xacro_arguments=xacro_arguments,
                                         base_iri=base_iri, max_bytes=max(limit, 1 << 26),
                                         description_limits=bounds)
    if is_xacro(filename):
        data, meshes = _expanded_single_xacro(data, filename, source, package_paths, xacro_arguments,
                                              max(limit, 1 << 26))
        if description_format(data) == "urdf":
            return _bounded(read_urdf(data, base_iri=base_iri, meshes=meshes, limits=bounds), bounds)
    kind = description_format(data)
    if kind == "urdf":
        return _bounded(read_urdf(data, source=source, package_paths=package_paths, base_iri=base_iri,
                                  limits=bounds), bounds)
    triples, warnings = parse_srdl(data, kind, base_iri=base_iri or document_base_iri(filename, "robot"),
                                   max_bytes=len(data), limits=bounds)
    return _bounded(model_from_srdl(triples, warnings=warnings, limits=bounds), bounds)


def _bounded(model: RobotModel, bounds: DescriptionLimits) -> RobotModel:
    # Before anything walks the chains (the kinematics, the reasoner): their cost grows
    # with links x chain depth.
    check_chain_cost(model.srdl, bounds)
    return model


def read_description_tree(tree: PackageTree, top_file: str | None, *,
                          xacro_arguments: Mapping[str, str] | None = None,
                          base_iri: str | None = None, max_bytes: int = 1 << 26,
                          description_limits: DescriptionLimits | None = None) -> RobotModel:
    """Read the description whose top file is ``top_file`` in a tree of packages (a folder on
    the command line, an extracted ZIP): xacro expanded with the tree's packages, meshes
    found in the tree.

    ``top_file`` may be left out when the tree holds one ``.urdf`` or ``.urdf.xacro`` file.

    Raises
    ------
    BadInput
        No such top file (the message lists the tree's description files), or what
        :func:`read_robot_description` refuses.
    PayloadTooLarge
        The description passes one of ``description_limits``.
    """
    bounds = description_limits or DescriptionLimits.from_settings()
    if top_file is None:
        tops = sorted(p for p in tree.root.rglob("*") if p.is_file()
                      and p.name.lower().endswith((".urdf", ".urdf.xacro")))
        if len(tops) != 1:
            listed = ", ".join(str(p.relative_to(tree.root)) for p in tops[:20]) or "none"
            raise BadInput(f"name the package's top file (\"file\" / --file); its URDF and xacro files "
                           f"are: {listed}", code="package_file_missing")
        top = tops[0]
    else:
        top = tree.file(top_file)
    data = checked_description(top.read_bytes(), max_bytes)
    if is_xacro(top.name):
        data = expand_xacro(top, packages=tree.packages, arguments=xacro_arguments,
                            confine=[tree.root] if tree.confined else None, max_bytes=max_bytes)
    if description_format(data) != "urdf":
        triples, warnings = parse_srdl(data, description_format(data),
                                       base_iri=base_iri or document_base_iri(top.name, "robot"),
                                       max_bytes=len(data), limits=bounds)
        return _bounded(model_from_srdl(triples, warnings=warnings, limits=bounds), bounds)
    return _bounded(read_urdf(data, base_iri=base_iri, meshes=lambda filename: tree.find_mesh(filename, top),
                              limits=bounds), bounds)


def enclosing_package(path: Path) -> dict[str, Path]:
    """The ROS package a file lies in (the nearest folder above it with a ``package.xml``),
    by name; empty if none."""
    for folder in Path(path).resolve().parents:
        if (folder / "package.xml").is_file():
            return dict(PackageTree.from_folder(folder).packages)
    return {}


def _expanded_single_xacro(data: bytes, filename: str | None, source: Path | None,
                           package_paths: Mapping[str, Path] | None,
                           arguments: Mapping[str, str] | None,
                           max_bytes: int) -> tuple[bytes, Callable[[str], Path | None] | None]:
    """A lone xacro file expanded: on the command line with its package and ``package_paths``,
    uploaded with nothing but itself (an include then says to upload the package ZIP)."""
    if source is not None:
        packages = {**enclosing_package(source), **{k: Path(v) for k, v in (package_paths or {}).items()}}
        urdf = expand_xacro(Path(source), packages=packages, arguments=arguments, max_bytes=max_bytes)
        return urdf, lambda mesh: find_mesh(mesh, Path(source), packages)
    with tempfile.TemporaryDirectory(prefix="roboearth-xacro-") as folder:
        top = Path(folder) / "robot.urdf.xacro"
        top.write_bytes(data)
        return expand_xacro(top, packages={}, arguments=arguments, confine=[Path(folder)],
                            max_bytes=max_bytes), None


def robot_info(model: RobotModel, *, laser: str | None = None,
               joint_positions: Mapping[str, float] | None = None,
               same_layer: Callable[[float, float], bool] | None = None) -> RobotInfo:
    """The base laser and the bounding box of ``model`` at ``joint_positions`` (others at 0).

    Parameters
    ----------
    laser:
        The laser's link name or IRI; chosen by :func:`kb.robot.kinematics.choose_base_laser` if omitted.
    joint_positions:
        Joint name -> position (radians or metres).
    same_layer:
        Whether two heights fall in one voxel layer of the environment at hand: candidates
        at different heights in one layer are then not ambiguous.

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
        candidates = (kinematics.LaserCandidate(link, round(height, 9), True, "named by the request"),)
    else:
        choice = kinematics.choose_base_laser(model, positions, same_layer=same_layer)
        link, height, candidates = choice.link, choice.height, choice.candidates
        warnings.extend(choice.warnings)
    box = kinematics.bounding_box(model, positions)
    if box.unknown:
        warnings.append(f"{len(box.unknown)} link(s) have collision geometry of unknown extent "
                        f"({', '.join(box.unknown[:5])}{', ...' if len(box.unknown) > 5 else ''}); "
                        "the bounding box counts only their frames")
    return RobotInfo(model.robot_iri, LaserInfo(link, model.links[link].iri or "", round(height, 9)),
                     tuple(round(v, 9) for v in box.minimum), tuple(round(v, 9) for v in box.maximum),
                     warnings, candidates)
