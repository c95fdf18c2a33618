"""Content-addressed bytes (OctoMaps, PGM, YAML, PNG) beside the store, one module per backend.

:mod:`kb.blobs.folder` keeps them in a folder of files named by their sha256.
"""

from kb.blobs.folder import BlobStore, sha256_hex

__all__ = ["BlobStore", "sha256_hex"]
