"""Untrusted descriptions, read and reasoned over within bounds, away from the web threads.

Everything a caller uploads as a description (a robot's URDF or SRDL through
``POST /api/robots`` or a map request's ``srdl``, the ``/validate`` page's file, an
environment's RDF description or semantic map) is read here: checked against the limits of
:mod:`kb.robot.limits` before each costly step, and the whole of the parsing and reasoning
done in a child process (:class:`kb.bounded.BoundedRunner`) killed at the
``description_time_limit`` and ``description_memory_limit`` settings. The calling thread
only waits on a pipe. What comes back is plain data the caller then stores.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

from kb.bounded import BoundedRunner
from kb.knowledge import KnowledgeBase, without_claims_on
from kb.robot.description import RobotInfo, description_format, document_base_iri, \
    read_robot_description, robot_info
from kb.robot.limits import DescriptionLimits
from kb.robot.model import RobotModel
from kb.robot.packages import PackageLimits
from kb.robot.reasoning import closure
from kb.robot.srdl import parse_srdl
from kb.errors import BadInput
from kb.store import Triple

if TYPE_CHECKING:
    from kb.robot.validate import Report

__all__ = ["ReasonedRobot", "description_runner", "description_limits", "reason_robot",
           "read_rdf_description", "validate_upload"]


def description_runner(knowledge_base: KnowledgeBase) -> BoundedRunner:
    """The knowledge base's one runner of description work (``knowledge_base.component``)."""
    settings = knowledge_base.settings
    return BoundedRunner(time_limit=settings.description_time_limit,
                         memory_limit_mib=settings.description_memory_limit,
                         concurrency=settings.description_workers,
                         what="reading and reasoning over the description",
                         time_setting="setting ROBOEARTH_DESCRIPTION_TIME_LIMIT",
                         memory_setting="setting ROBOEARTH_DESCRIPTION_MEMORY_LIMIT")


def description_limits(knowledge_base: KnowledgeBase) -> DescriptionLimits:
    return DescriptionLimits.from_settings(knowledge_base.settings)


@dataclass
class ReasonedRobot:
    """A robot description read, checked and reasoned over: what registering it stores.

    ``model.srdl`` is the description as it will be stored (claims on the service's own
    IRIs left out, which ``model.warnings`` says); ``inferred`` the OWL 2 RL closure.
    """

    model: RobotModel
    info: RobotInfo
    inferred: list[Triple]


def reason_robot(knowledge_base: KnowledgeBase, data: bytes, filename: str | None = None, *,
                 laser: str | None = None, top_file: str | None = None,
                 xacro_arguments: Mapping[str, str] | None = None,
                 same_layer: Callable[[float, float], bool] | None = None) -> ReasonedRobot:
    """Read a robot description (a package ZIP unpacked and a xacro expanded, capped by the
    ``package_max_*`` settings), derive its laser and box, reason over it, in a bounded child.

    ``same_layer`` must be picklable (:meth:`kb.service.requests.MapService.same_layer`'s is).

    Raises
    ------
    PayloadTooLarge
        The upload or one of its costs passes a limit (the message names it and its setting).
    BadInput
        Anything :func:`~kb.robot.description.read_robot_description` or
        :func:`~kb.robot.description.robot_info` refuses.
    ServiceBusy
        Every child was busy for the whole time limit.
    """
    settings = knowledge_base.settings
    return knowledge_base.component(description_runner).run(
        _reason_robot, data, filename, laser, settings.base_iri, settings.max_upload_bytes,
        description_limits(knowledge_base), _ReadingOptions(top_file, dict(xacro_arguments or {}), same_layer,
                                                            PackageLimits.from_settings(settings)))


def read_rdf_description(knowledge_base: KnowledgeBase, data: bytes, name: str | None) -> list[Triple]:
    """The triples of an uploaded RDF/XML or Turtle document (an environment's description or
    semantic map), read as safely as an SRDL, within the limits, in a bounded child; claims
    on the service's own IRIs are left out.

    Raises
    ------
    BadInput
        It is not RDF (a URDF, say) or does not parse.
    PayloadTooLarge
        It passes a limit.
    """
    settings = knowledge_base.settings
    return knowledge_base.component(description_runner).run(
        _read_rdf, data, name, settings.base_iri, settings.max_upload_bytes,
        description_limits(knowledge_base))


def validate_upload(knowledge_base: KnowledgeBase, data: bytes, filename: str | None, *,
                    top_file: str | None = None, xacro_arguments: Mapping[str, str] | None = None) -> Report:
    """:func:`kb.robot.validate.validate_description` of an upload (a package's ``top_file``,
    a xacro's arguments), within the limits, in a bounded child."""
    settings = knowledge_base.settings
    return knowledge_base.component(description_runner).run(
        _validate, data, filename, settings.max_upload_bytes, description_limits(knowledge_base),
        _ReadingOptions(top_file, dict(xacro_arguments or {}), None, PackageLimits.from_settings(settings)))


# -- the work done in the child ---------------------------------------------------------

@dataclass(frozen=True)
class _ReadingOptions:
    """How a robot upload is read beyond its bytes (a package's top file, xacro arguments,
    the voxel-layer rule of an environment, the package caps)."""

    top_file: str | None
    xacro_arguments: dict
    same_layer: Callable[[float, float], bool] | None
    package_limits: PackageLimits


def _reason_robot(data: bytes, filename: str | None, laser: str | None, base_iri: str,
                  max_bytes: int, limits: DescriptionLimits, options: _ReadingOptions) -> ReasonedRobot:
    model = read_robot_description(data, filename, max_bytes=max_bytes, top_file=options.top_file,
                                   xacro_arguments=options.xacro_arguments, limits=options.package_limits,
                                   description_limits=limits)
    model.srdl, dropped = without_claims_on(model.srdl, base_iri)
    if dropped:
        model.warnings.append(f"{dropped} triple(s) about the service's own IRIs ({base_iri}...) "
                              "were left out of the description")
    info = robot_info(model, laser=laser, same_layer=options.same_layer)
    return ReasonedRobot(model, info, closure(model.srdl, limits=limits))


def _read_rdf(data: bytes, name: str | None, base_iri: str, max_bytes: int,
              limits: DescriptionLimits) -> list[Triple]:
    kind = description_format(data)
    if kind == "urdf":
        raise BadInput(f"{name or 'the file'} is a URDF, not an RDF document", code="bad_description")
    triples, _ = parse_srdl(data, kind, base_iri=document_base_iri(name, "description"),
                            max_bytes=max_bytes, limits=limits)
    # What a document says about the service's own resources (an environment's floor
    # height, a map) is the service's to say: those triples are left out.
    kept, _ = without_claims_on(triples, base_iri)
    return kept


def _validate(data: bytes, filename: str | None, max_bytes: int, limits: DescriptionLimits,
              options: _ReadingOptions) -> Report:
    from kb.robot.validate import validate_description  # pyshacl: imported where it is used

    return validate_description(data, filename, max_bytes=max_bytes, top_file=options.top_file,
                                xacro_arguments=options.xacro_arguments, limits=options.package_limits,
                                description_limits=limits)
