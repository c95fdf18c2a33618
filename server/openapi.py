"""The OpenAPI 3.1 description of every route, served at ``/openapi.json``.

A test checks that every route of the application appears here, and schemathesis
runs over it: a route added without its description fails the suite.
"""

from __future__ import annotations

import kb

_ERROR = {"$ref": "#/components/responses/Error"}
_UID = {"type": "string", "pattern": r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$"}
_JSON_OBJECT = {"application/json": {"schema": {"type": "object"}}}
_JSON_ARRAY = {"application/json": {"schema": {"type": "array", "items": {"type": "object"}}}}
_RESOURCE = {**_JSON_OBJECT, "text/turtle": {"schema": {"type": "string"}}}
_BEARER = [{"bearer": []}]


def _path_uid(name: str = "uid") -> dict:
    return {"name": name, "in": "path", "required": True, "schema": _UID}


def _multipart(properties: dict, required: list[str]) -> dict:
    return {"required": True, "content": {"multipart/form-data": {
        "schema": {"type": "object", "properties": properties, "required": required}}}}


_FILE = {"type": "string", "format": "binary"}
_WRITE_ERRORS = {"400": _ERROR, "401": _ERROR, "403": _ERROR, "404": _ERROR, "409": _ERROR,
                 "413": _ERROR, "415": _ERROR, "503": _ERROR}


_SPARQL_RESULTS = {media: {"schema": {"type": "string"}} for media in (
    "application/sparql-results+json", "application/sparql-results+xml", "text/csv",
    "text/tab-separated-values", "text/turtle", "application/n-triples", "application/rdf+xml",
    "application/ld+json")}
_SPARQL_RESPONSES = {"200": {"description": "The answer, in the negotiated format", "content": _SPARQL_RESULTS},
                     "400": _ERROR, "406": _ERROR, "415": _ERROR, "503": _ERROR}
_GRAPH_URIS = [{"name": name, "in": "query", "required": False, "style": "form", "explode": True,
                "schema": {"type": "array", "items": {"type": "string"}}}
               for name in ("default-graph-uri", "named-graph-uri")]
_SPARQL = {
    "get": {"summary": "SPARQL 1.1 Protocol query (read-only; updates are refused)",
            "parameters": [{"name": "query", "in": "query", "required": True, "schema": {"type": "string"}},
                           *_GRAPH_URIS],
            "responses": _SPARQL_RESPONSES},
    "post": {"summary": "SPARQL 1.1 Protocol query by POST (form or application/sparql-query)",
             "parameters": _GRAPH_URIS,
             "requestBody": {"required": True, "content": {
                 "application/x-www-form-urlencoded": {"schema": {
                     "type": "object", "required": ["query"], "properties": {"query": {"type": "string"}}}},
                 "application/sparql-query": {"schema": {"type": "string"}}}},
             "responses": _SPARQL_RESPONSES},
}


def openapi_document() -> dict:
    """The document; built on each call so that it is always the code's own."""
    return {
        "openapi": "3.1.0",
        "info": {"title": "RoboEarth map service", "version": kb.__version__,
                 "description": "Robots share OctoMaps and self-descriptions and get 2D maps "
                                "(map_server files) cut for their own shape."},
        "components": {
            "securitySchemes": {"bearer": {"type": "http", "scheme": "bearer"}},
            "responses": {"Error": {"description": "An error", "content": {"application/json": {"schema": {
                "type": "object", "required": ["error"],
                "properties": {"error": {"type": "object", "required": ["code", "message"], "properties": {
                    "code": {"type": "string"}, "message": {"type": "string"}}}}}}}}},
        },
        "paths": {
            "/healthz": {"get": {"summary": "Liveness and store check",
                                 "responses": {"200": {"description": "OK", "content": _JSON_OBJECT}}}},
            "/openapi.json": {"get": {"summary": "This document",
                                      "responses": {"200": {"description": "OK", "content": _JSON_OBJECT}}}},
            "/api/environments": {
                "get": {"summary": "List environments",
                        "responses": {"200": {"description": "Environments", "content": _JSON_ARRAY}}},
                "post": {"summary": "Register an environment: an OctoMap and/or an RDF description",
                         "security": _BEARER,
                         "requestBody": _multipart({"uid": _UID, "label": {"type": "string"},
                                                    "floor_height": {"type": "number"},
                                                    "octomap": _FILE, "description": _FILE}, ["uid"]),
                         "responses": {"201": {"description": "Created", "content": _JSON_OBJECT},
                                       **_WRITE_ERRORS}},
            },
            "/api/environments/{uid}": {"get": {
                "summary": "One environment, its OctoMap and its maps (JSON, or Turtle by Accept)",
                "parameters": [_path_uid()],
                "responses": {"200": {"description": "The environment", "content": _RESOURCE},
                              "400": _ERROR, "404": _ERROR}}},
            "/api/environments/{uid}/octomaps": {"post": {
                "summary": "Upload a new OctoMap revision and make it current", "security": _BEARER,
                "parameters": [_path_uid()],
                "requestBody": _multipart({"octomap": _FILE}, ["octomap"]),
                "responses": {"201": {"description": "Added", "content": _JSON_OBJECT}, **_WRITE_ERRORS}}},
            "/api/environments/{uid}/octomap-updates": {"post": {
                "summary": "Fuse a partial OctoMap (.bt/.ot, same resolution) into the current "
                           "revision, as octomap's updateNode; the result is a new revision",
                "security": _BEARER, "parameters": [_path_uid()],
                "requestBody": _multipart({"octomap": _FILE}, ["octomap"]),
                "responses": {"201": {"description": "The new revision", "content": _JSON_OBJECT},
                              **_WRITE_ERRORS}}},
            "/api/environments/{uid}/revisions": {"get": {
                "summary": "Every OctoMap revision, newest first, with its changes",
                "parameters": [_path_uid()],
                "responses": {"200": {"description": "Revisions", "content": _JSON_ARRAY},
                              "400": _ERROR, "404": _ERROR}}},
            "/api/environments/{uid}/remaking": {"get": {
                "summary": "Progress of the maps being remade after a new revision",
                "parameters": [_path_uid()],
                "responses": {"200": {"description": "Job counts and unfinished jobs", "content": _JSON_OBJECT},
                              "400": _ERROR, "404": _ERROR}}},
            "/api/subscriptions": {
                "get": {"summary": "List webhook subscriptions", "security": _BEARER,
                        "responses": {"200": {"description": "Subscriptions", "content": _JSON_ARRAY},
                                      "401": _ERROR, "403": _ERROR}},
                "post": {"summary": "Subscribe a URL to events; the answer shows the signing secret once",
                         "security": _BEARER,
                         "requestBody": {"required": True, "content": {"application/json": {"schema": {
                             "type": "object", "required": ["url"],
                             "properties": {"url": {"type": "string"}, "environment": _UID,
                                            "events": {"type": "array", "items": {
                                                "type": "string",
                                                "enum": ["octomap.revised", "map.generated", "map.superseded"]}}}}}}},
                         "responses": {"201": {"description": "Subscribed", "content": _JSON_OBJECT},
                                       **_WRITE_ERRORS}},
            },
            "/api/subscriptions/{subscription_id}": {
                "get": {"summary": "One subscription (never its secret)", "security": _BEARER,
                        "parameters": [_path_uid("subscription_id")],
                        "responses": {"200": {"description": "The subscription", "content": _JSON_OBJECT},
                                      "401": _ERROR, "403": _ERROR, "404": _ERROR}},
                "delete": {"summary": "End a subscription", "security": _BEARER,
                           "parameters": [_path_uid("subscription_id")],
                           "responses": {"204": {"description": "Deleted"},
                                         "401": _ERROR, "403": _ERROR, "404": _ERROR}},
            },
            "/api/subscriptions/{subscription_id}/deliveries": {"get": {
                "summary": "A subscription's deliveries: state, attempts, next attempt, last outcome",
                "security": _BEARER, "parameters": [_path_uid("subscription_id")],
                "responses": {"200": {"description": "Deliveries", "content": _JSON_ARRAY},
                              "401": _ERROR, "403": _ERROR, "404": _ERROR}}},
            "/api/events": {"get": {
                "summary": "Server-Sent Events: octomap.revised, map.generated, map.superseded",
                "description": "Resumes after the Last-Event-ID header (or last_event_id); without it, "
                               "starts with the next event.",
                "parameters": [{"name": "environment", "in": "query", "required": False, "schema": _UID},
                               {"name": "last_event_id", "in": "query", "required": False,
                                "schema": {"type": "string", "pattern": "^[0-9]{20}-[0-9]{6}$"}}],
                "responses": {"200": {"description": "The event stream",
                                      "content": {"text/event-stream": {"schema": {"type": "string"}}}},
                              "400": _ERROR, "404": _ERROR, "503": _ERROR}}},
            "/api/environments/{uid}/scans": {"post": {
                "summary": "Insert scans into the current OctoMap (or a new one) as octomap's "
                           "insertPointCloud does; the result is a new revision",
                "description": "scan: one or more files (octomap ScanGraph .graph, scan log, PLY or "
                               "PCD, optionally bzip2). poses: a JSON array with one entry per scan "
                               "file, in order: null, or {origin: [x, y, z], orientation: [w, x, y, z]} "
                               "or {origin, rpy: [roll, pitch, yaw]} for a point cloud. resolution "
                               "(metres) is needed when the environment has no OctoMap yet. The sensor "
                               "model defaults to octomap's (0.7, 0.4, 0.1192, 0.971).",
                "security": _BEARER,
                "parameters": [_path_uid()],
                "requestBody": _multipart({"scan": {"type": "array", "items": _FILE},
                                           "poses": {"type": "string"},
                                           "resolution": {"type": "number"},
                                           "max_range": {"type": "number"},
                                           "prob_hit": {"type": "number"}, "prob_miss": {"type": "number"},
                                           "clamp_min": {"type": "number"}, "clamp_max": {"type": "number"}},
                                          ["scan"]),
                "responses": {"201": {"description": "The environment with its new revision",
                                      "content": _JSON_OBJECT}, **_WRITE_ERRORS}}},
            "/api/environments/{uid}/semantic-maps": {"post": {
                "summary": "Attach a KnowRob semantic environment map (OWL)", "security": _BEARER,
                "parameters": [_path_uid()],
                "requestBody": _multipart({"semantic_map": _FILE}, ["semantic_map"]),
                "responses": {"201": {"description": "Attached", "content": _JSON_OBJECT}, **_WRITE_ERRORS}}},
            "/api/environments/{uid}/maps": {"post": {
                "summary": "Upload a robot's own 2D map (map_server YAML and image)", "security": _BEARER,
                "parameters": [_path_uid()],
                "requestBody": _multipart({"yaml": _FILE, "image": _FILE}, ["yaml", "image"]),
                "responses": {"201": {"description": "Stored", "content": _JSON_OBJECT}, **_WRITE_ERRORS}}},
            "/api/robots": {
                "get": {"summary": "List robots",
                        "responses": {"200": {"description": "Robots", "content": _JSON_ARRAY}}},
                "post": {"summary": "Register a robot from its URDF, xacro, SRDL (RDF/XML or Turtle) "
                                    "or a ZIP of its description package(s) with their meshes",
                         "description": "A ZIP names its top file in `file`; `arg` (repeatable) gives "
                                        "xacro arguments as name:=value; `environment` lets laser "
                                        "candidates in one voxel layer of that environment stand for each other.",
                         "security": _BEARER,
                         "requestBody": _multipart({"uid": _UID, "description": _FILE,
                                                    "laser": {"type": "string"}, "file": {"type": "string"},
                                                    "arg": {"type": "array", "items": {"type": "string"}},
                                                    "environment": {"type": "string"}},
                                                   ["uid", "description"]),
                         "responses": {"201": {"description": "Created", "content": _JSON_OBJECT},
                                       **_WRITE_ERRORS}},
            },
            "/api/robots/{uid}": {"get": {
                "summary": "One robot: its base laser, bounding box and served maps (JSON, or Turtle)",
                "parameters": [_path_uid()],
                "responses": {"200": {"description": "The robot", "content": _RESOURCE},
                              "400": _ERROR, "404": _ERROR}}},
            "/api/map-requests": {"post": {
                "summary": "The maps of an environment that suit a robot, made if missing",
                "description": "Public when it names stored resources; attaching srdl stores a robot "
                               "and needs a bearer token.",
                "requestBody": {"required": True, "content": {"application/json": {"schema": {
                    "type": "object",
                    "properties": {
                        "environment": _UID, "environment_query": {"type": "string"},
                        "robot": _UID, "srdl": {"type": "string"}, "laser": {"type": "string"},
                        "joint_positions": {"type": "object", "additionalProperties": {"type": "number"}},
                    }}}}},
                "responses": {"200": {"description": "The maps", "content": _JSON_OBJECT},
                              "400": _ERROR, "401": _ERROR, "403": _ERROR, "404": _ERROR,
                              "409": _ERROR, "413": _ERROR, "415": _ERROR, "503": _ERROR}}},
            "/api/maps/{map_id}": {"get": {
                "summary": "One map's metadata (JSON, or its graph as Turtle)",
                "parameters": [_path_uid("map_id")],
                "responses": {"200": {"description": "The map", "content": _RESOURCE},
                              "400": _ERROR, "404": _ERROR}}},
            "/api/maps/{map_id}/voxels": {"get": {
                "summary": "The boxes a 3D view draws of a map's OctoMap (an OctoMap revision, or the "
                           "one a 2D map was cut from), binary and gzipped",
                "description": "Little-endian: b'RVX1', uint32 occupied boxes, uint32 free boxes, uint32 "
                               "depth of the cut, uint32 flags (1 = colours follow), float32 resolution, "
                               "float32[3] lower and float32[3] upper corner of all leaves; then per box "
                               "float32 centre x, y, z and edge (metres), occupied boxes first; then "
                               "uint8 r, g, b per occupied box for colour maps, padded to 4 bytes. The "
                               "cut is the deepest whose occupied boxes fit max_boxes (default 30000); "
                               "deeper leaves are drawn as their ancestor, occupied if any leaf below is.",
                "parameters": [_path_uid("map_id"),
                               {"name": "max_boxes", "in": "query", "required": False,
                                "schema": {"type": "integer", "minimum": 1, "maximum": 4000000}},
                               {"name": "free", "in": "query", "required": False,
                                "schema": {"type": "string", "enum": ["0", "1"]}}],
                "responses": {"200": {"description": "The boxes",
                                      "content": {"application/octet-stream": {"schema": _FILE}}},
                              "304": {"description": "Not modified (If-None-Match)"},
                              "400": _ERROR, "404": _ERROR}}},
            "/api/maps/{map_id}.{role}": {"get": {
                "summary": "A map's file: pgm, yaml, png, zip (YAML + image), bt, ot, or changes (a remade map's changes, PNG)",
                "parameters": [_path_uid("map_id"),
                               {"name": "role", "in": "path", "required": True,
                                "schema": {"type": "string", "enum": ["pgm", "yaml", "png", "zip", "bt", "ot", "owl", "changes"]}}],
                "responses": {"200": {"description": "The file",
                                      "content": {"application/octet-stream": {"schema": _FILE}}},
                              "304": {"description": "Not modified (If-None-Match)"},
                              "400": _ERROR, "404": _ERROR}}},
            "/sparql": _SPARQL,
            "/sparql/": _SPARQL,
            "/sparql/examples": {"get": {
                "summary": "The named queries (name, description, parameters, text)",
                "responses": {"200": {"description": "Queries", "content": _JSON_ARRAY}}}},
        },
    }
