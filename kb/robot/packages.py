"""Description packages: a ROS package's folder, or a ZIP of one or several, read safely.

A robot description as ROS ships it is a package (``package.xml``, ``urdf/``, ``meshes/``)
whose xacro files include each other through ``$(find NAME)`` and name meshes as
``package://NAME/...``. :class:`PackageTree` is such a tree on disk with its packages by
name; :func:`extract_package_zip` makes one from an uploaded ZIP, which is untrusted:

- at most ``max_files`` entries, ``max_bytes`` uncompressed bytes in all, and no entry (nor
  the whole) compressed more than ``max_ratio`` times: a ZIP bomb is refused before it is
  inflated, and the sizes it declares are enforced while it is read;
- no entry outside the tree (absolute, ``..``, a drive), no symbolic link, no encrypted entry.

Each refusal names the cap and its setting; nothing is left on disk when one is refused
(the caller's temporary folder holds the tree).
"""

from __future__ import annotations

import posixpath
import stat
import zipfile
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path

from defusedxml import ElementTree as SafeElementTree

from kb.errors import BadInput, PayloadTooLarge

#: The first bytes of a ZIP file (a local file header, or the end record of an empty one).
_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")
_CHUNK = 1 << 20


def is_zip(data: bytes) -> bool:
    """Whether ``data`` is a ZIP file, from its first bytes."""
    return data[:4] in _ZIP_MAGIC


@dataclass(frozen=True)
class PackageLimits:
    """The caps on an uploaded package ZIP (settings ``package_max_*``)."""

    max_files: int = 10_000
    max_bytes: int = 256 * 1024 * 1024
    max_ratio: float = 100.0

    @classmethod
    def from_settings(cls, settings) -> PackageLimits:
        return cls(settings.package_max_files, settings.package_max_bytes, settings.package_max_ratio)


@dataclass
class PackageTree:
    """A folder of one or several ROS packages, their folders by package name."""

    root: Path
    packages: dict[str, Path] = field(default_factory=dict)
    #: Whether every file read must lie inside ``root`` (an upload's tree).
    confined: bool = True

    @classmethod
    def from_folder(cls, root: Path, *, confined: bool = False) -> PackageTree:
        """The packages under ``root``: each folder holding a ``package.xml``, by its ``<name>``
        (else the folder's name); then each top folder by its name (a ZIP of a package
        without its manifest), and ``root`` itself by its name."""
        root = Path(root).resolve()
        packages: dict[str, Path] = {}
        for manifest in sorted(root.rglob("package.xml")):
            if manifest.is_file() and not manifest.is_symlink():
                packages.setdefault(_package_name(manifest), manifest.parent)
        for folder in sorted(root.iterdir()):
            if folder.is_dir() and not folder.is_symlink():
                packages.setdefault(folder.name, folder)
        packages.setdefault(root.name, root)
        return cls(root, packages, confined)

    def file(self, relative: str) -> Path:
        """The file at ``relative`` (a path inside the tree, ``/``-separated).

        Raises
        ------
        BadInput
            No such file (the message lists the tree's description files), or a path out of it.
        """
        path = (self.root / relative.strip().lstrip("/")).resolve()
        if not path.is_relative_to(self.root) or not path.is_file():
            found = sorted(str(p.relative_to(self.root)) for p in self.root.rglob("*")
                           if p.is_file() and p.name.lower().endswith((".urdf", ".xacro", ".owl", ".ttl")))
            raise BadInput(f"the package has no file {relative!r}; its description files are: "
                           f"{', '.join(found[:20]) or 'none'}", code="package_file_missing")
        return path

    def find_mesh(self, filename: str, source: Path | None = None) -> Path | None:
        """The file a mesh reference names (``package://NAME/REST``, ``file://`` inside the tree,
        or a path relative to ``source``), or ``None``; never a file outside the tree."""
        if filename.startswith("package://"):
            package, _, rest = filename[len("package://"):].partition("/")
            base = self.packages.get(package)
            candidate = base / rest if base is not None else None
        elif filename.startswith("file://"):
            candidate = Path(filename[len("file://"):])
        else:
            candidate = (Path(source).parent if source is not None else self.root) / filename
        if candidate is None:
            return None
        resolved = candidate.resolve()
        if self.confined and not resolved.is_relative_to(self.root):
            return None
        return resolved if resolved.is_file() else None


def _package_name(manifest: Path) -> str:
    try:
        root = SafeElementTree.fromstring(manifest.read_bytes()[:1 << 20], forbid_dtd=True)
        name = (root.findtext("name") or "").strip()
    except Exception:  # noqa: BLE001 - a broken manifest names its package by its folder
        name = ""
    return name or manifest.parent.name


def extract_package_zip(data: bytes, destination: Path, limits: PackageLimits) -> PackageTree:
    """Check and unpack a ZIP of description packages into the folder ``destination``.

    Raises
    ------
    BadInput
        Not a ZIP (``bad_zip``), an entry outside the tree (``zip_path_outside``), a
        symbolic link (``zip_link``), an encrypted entry (``zip_encrypted``).
    PayloadTooLarge
        More entries than ``max_files`` (``zip_too_many_files``), more uncompressed bytes
        than ``max_bytes`` (``zip_too_large``), an entry or the whole compressed more than
        ``max_ratio`` times (``zip_ratio``).
    """
    try:
        archive = zipfile.ZipFile(BytesIO(data))
        entries = archive.infolist()
    except (zipfile.BadZipFile, ValueError, EOFError) as error:
        raise BadInput(f"the description package is not a readable ZIP file: {error}", code="bad_zip") from None
    if len(entries) > limits.max_files:
        raise PayloadTooLarge(f"the ZIP has {len(entries)} entries; the cap is {limits.max_files} "
                              "(setting ROBOEARTH_PACKAGE_MAX_FILES)", code="zip_too_many_files")
    declared = 0
    for entry in entries:
        _check_entry(entry, limits)
        declared += entry.file_size
    if declared > limits.max_bytes:
        raise PayloadTooLarge(f"the ZIP holds {declared} bytes uncompressed; the cap is {limits.max_bytes} "
                              "(setting ROBOEARTH_PACKAGE_MAX_BYTES)", code="zip_too_large")
    if declared > limits.max_ratio * max(len(data), 1):
        raise PayloadTooLarge(f"the ZIP inflates {declared / max(len(data), 1):.0f} times its size; the cap "
                              f"is {limits.max_ratio:g} (setting ROBOEARTH_PACKAGE_MAX_RATIO)", code="zip_ratio")
    root = Path(destination).resolve()
    written = 0
    for entry in entries:
        target = root / entry.filename
        if entry.is_dir():
            target.mkdir(parents=True, exist_ok=True)
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        size = 0
        try:
            with archive.open(entry) as source, open(target, "wb") as sink:
                # The sizes an entry declares are the attacker's: count what inflates.
                while chunk := source.read(_CHUNK):
                    size += len(chunk)
                    written += len(chunk)
                    if size > entry.file_size or written > limits.max_bytes:
                        raise PayloadTooLarge(
                            f"ZIP entry {entry.filename!r} inflates past the size it declares or past "
                            f"the cap of {limits.max_bytes} bytes (setting ROBOEARTH_PACKAGE_MAX_BYTES)",
                            code="zip_too_large")
                    sink.write(chunk)
        except (zipfile.BadZipFile, OSError, EOFError, NotImplementedError) as error:
            raise BadInput(f"ZIP entry {entry.filename!r} cannot be read: {error}", code="bad_zip") from None
    return PackageTree.from_folder(root, confined=True)


def _check_entry(entry: zipfile.ZipInfo, limits: PackageLimits) -> None:
    name = entry.filename
    normal = posixpath.normpath(name.replace("\\", "/"))
    if (name.startswith(("/", "\\")) or "\\" in name or (len(name) > 1 and name[1] == ":")
            or normal == ".." or normal.startswith("../") or "\x00" in name):
        raise BadInput(f"ZIP entry {name!r} lies outside the package (absolute, or through '..'); "
                       "the cap is: no path outside the ZIP's own tree", code="zip_path_outside")
    if stat.S_ISLNK(entry.external_attr >> 16):
        raise BadInput(f"ZIP entry {name!r} is a symbolic link; the cap is: no links in a package ZIP",
                       code="zip_link")
    if entry.flag_bits & 0x1:
        raise BadInput(f"ZIP entry {name!r} is encrypted", code="zip_encrypted")
    if entry.file_size > limits.max_ratio * max(entry.compress_size, 1) and entry.file_size > _CHUNK:
        raise PayloadTooLarge(f"ZIP entry {name!r} inflates {entry.file_size / max(entry.compress_size, 1):.0f} "
                              f"times; the cap is {limits.max_ratio:g} (setting ROBOEARTH_PACKAGE_MAX_RATIO)",
                              code="zip_ratio")
