"""Representative graphs, named as DESIGN.md names them, for the SPARQL tests and benchmark.

The upload API is built elsewhere; until it lands these go straight into the store
through :class:`kb.store.GraphStore`, one named graph per resource.
"""

from __future__ import annotations

from rdflib import Literal, URIRef
from rdflib.namespace import PROV, RDF, RDFS, XSD

from kb.knowledge import KnowledgeBase
from kb.vocab import RE, ROBOEARTH, SRDL2_COMP

ENVIRONMENTS = {"kitchen": "TUM kitchen", "lab": "Robot lab", "hospital-ward": "Hospital ward 3"}
ROBOTS = {"pr2": "PR2", "amigo": "AMIGO"}


def environment_graph(knowledge_base: KnowledgeBase, uid: str, label: str) -> tuple[str, list]:
    iri = knowledge_base.iri("environments", uid)
    node = URIRef(iri)
    return iri, [
        (node, RDF.type, RE.Environment),
        (node, RE.uid, Literal(uid)),
        (node, RDFS.label, Literal(label, lang="en")),
        (node, RE.floorHeight, Literal(0.0, datatype=XSD.double)),
        (node, RE.currentOctoMap, URIRef(knowledge_base.iri("maps", f"octomap-{uid}"))),
    ]


def robot_graph(knowledge_base: KnowledgeBase, uid: str, label: str) -> tuple[str, list]:
    iri = knowledge_base.iri("robots", uid)
    node = URIRef(iri)
    individual = URIRef(f"http://knowrob.org/kb/{uid}.owl#{uid}_robot1")
    laser = URIRef(f"http://knowrob.org/kb/{uid}.owl#{uid}_base_laser")
    return iri, [
        (node, RDF.type, RE.Robot),
        (node, RE.uid, Literal(uid)),
        (node, RDFS.label, Literal(label)),
        (node, RE.describes, individual),
        (individual, RDF.type, SRDL2_COMP.Robot),
        (individual, SRDL2_COMP.subComponent, laser),
        (laser, RDF.type, SRDL2_COMP.LaserScanner),
    ]


_MAP_CLASSES = {"localization": RE.LocalizationMap, "navigation": RE.NavigationMap,
                "octomap": ROBOEARTH.OctoMap}


def map_graph(knowledge_base: KnowledgeBase, map_id: str, environment_uid: str,
              kind: str, height: float) -> tuple[str, list]:
    iri = knowledge_base.iri("maps", map_id)
    node = URIRef(iri)
    environment = URIRef(knowledge_base.iri("environments", environment_uid))
    return iri, [
        (node, RDF.type, _MAP_CLASSES[kind]),
        (node, RE.mapKind, Literal(kind)),
        (node, RE.forEnvironment, environment),
        (node, RE.height, Literal(height, datatype=XSD.double)),
        (node, RE.resolution, Literal(0.05, datatype=XSD.double)),
        (node, PROV.wasDerivedFrom, URIRef(knowledge_base.iri("maps", f"octomap-{environment_uid}"))),
        (node, ROBOEARTH.linkToMapFile, Literal(f"{map_id}.pgm")),
    ]


def seed(knowledge_base: KnowledgeBase, maps: int = 6) -> None:
    """Three environments, two robots and ``maps`` maps (one graph each)."""
    store = knowledge_base.store
    for uid, label in ENVIRONMENTS.items():
        store.add_to_graph(*environment_graph(knowledge_base, uid, label))
    for uid, label in ROBOTS.items():
        store.add_to_graph(*robot_graph(knowledge_base, uid, label))
    environments = list(ENVIRONMENTS)
    for number in range(maps):
        kind = ("localization", "navigation", "octomap")[number % 3]
        store.add_to_graph(*map_graph(knowledge_base, f"map-{number:05d}",
                                      environments[number % len(environments)], kind, 0.1 * (number % 20)))
