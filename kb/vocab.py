"""The IRIs of the vocabularies the service reads and writes, in one place."""

from __future__ import annotations

from rdflib import Namespace
from rdflib.namespace import OWL, PROV, RDF, RDFS, XSD

#: The service's own terms (``ontologies/roboearth-service.ttl``).
RE = Namespace("http://www.roboearth.org/kb/mapservice#")
#: RoboEarth's ontology (OctoMap, OccupancyGridMap, linkToMapFile, ...).
ROBOEARTH = Namespace("http://www.roboearth.org/kb/roboearth.owl#")
#: KnowRob's base ontology, in the knowrob.org family every file is normalised to.
KNOWROB = Namespace("http://knowrob.org/kb/knowrob.owl#")
SRDL2 = Namespace("http://knowrob.org/kb/srdl2.owl#")
SRDL2_COMP = Namespace("http://knowrob.org/kb/srdl2-comp.owl#")
SRDL2_CAP = Namespace("http://knowrob.org/kb/srdl2-cap.owl#")

#: The sixteen entries m00 ... m33 of a knowrob:RotationMatrix3D, row by row.
MATRIX_ENTRIES = tuple(KNOWROB[f"m{row}{col}"] for row in range(4) for col in range(4))

#: Prefixes offered to SPARQL users and used when writing Turtle.
PREFIXES: dict[str, str] = {
    "re": str(RE),
    "roboearth": str(ROBOEARTH),
    "knowrob": str(KNOWROB),
    "srdl2": str(SRDL2),
    "srdl2-comp": str(SRDL2_COMP),
    "srdl2-cap": str(SRDL2_CAP),
    "prov": str(PROV),
    "rdf": str(RDF),
    "rdfs": str(RDFS),
    "owl": str(OWL),
    "xsd": str(XSD),
}

__all__ = ["RE", "ROBOEARTH", "KNOWROB", "SRDL2", "SRDL2_COMP", "SRDL2_CAP", "PROV", "RDF",
           "RDFS", "OWL", "XSD", "PREFIXES", "MATRIX_ENTRIES"]
