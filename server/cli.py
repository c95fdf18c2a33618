"""The ``roboearth`` command line."""

from __future__ import annotations

import contextlib

import click

from kb.errors import RoboEarthError


class _Group(click.Group):
    """Report knowledge base errors as one clear line and exit 1, never a traceback."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except RoboEarthError as error:
            raise click.ClickException(error.message) from None


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="roboearth")
def main() -> None:
    """RoboEarth map service: share OctoMaps and robot descriptions, get 2D maps."""


@main.command()
@click.option("--data", "data_dir", type=click.Path(file_okay=False),
              help="Data directory (default $ROBOEARTH_DATA or ./roboearth-data).")
@click.option("--host", default="127.0.0.1", show_default=True)
@click.option("--port", default=5000, show_default=True, type=int)
@click.option("--demo", is_flag=True, help="Seed a demo environment and robot if they are missing.")
def serve(data_dir: str | None, host: str, port: int, demo: bool) -> None:
    """Run the web service on its embedded on-disk store (one process, threads)."""
    import signal
    import sys

    from werkzeug.serving import run_simple

    from server.app import create_app

    config = {"data": data_dir} if data_dir else {}
    app = create_app(config)
    knowledge_base = app.extensions["roboearth"]
    if demo:
        from kb.service.demo import seed_demo

        for added in seed_demo(knowledge_base):
            click.echo(f"demo: added {added}")
    click.echo(f"serving {knowledge_base.settings.data} on http://{host}:{port}/")
    # SIGTERM (a service manager, a test) exits through Python, so the knowledge base is
    # closed (see create_app) and its query workers end with the server.
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(0))
    run_simple(host, port, app, threaded=True)


@main.command()
@click.option("--server", "server_url", required=True, help="The service's URL, e.g. http://host:5000.")
@click.option("--environment", required=True, help="The environment's uid.")
@click.option("-o", "--output", "folder", required=True, type=click.Path(file_okay=False),
              help="Folder that holds the local map files.")
@click.option("--robot", help="Keep only the maps that served this robot (a uid).")
@click.option("--max-events", type=int, help="Stop after this many events (default: never).")
def watch(server_url: str, environment: str, folder: str, robot: str | None, max_events: int | None) -> None:
    """Keep local map files current: follow the environment's events, print each change."""
    from pathlib import Path

    from roboearth.client import Client
    from roboearth.watch import Watcher

    with _client_errors(server_url):
        Watcher(Client(server_url, timeout=30.0), environment, Path(folder), robot=robot,
                say=lambda line: click.echo(line)).run(max_events)


@contextlib.contextmanager
def _client_errors(server_url: str):
    """A robot-side client's failures (roboearth.client) as one-line command errors."""
    from roboearth.client import HashMismatch, ServiceError

    try:
        yield
    except ServiceError as error:
        raise click.ClickException(f"the service refused: {error.message} ({error.status} {error.code})") from None
    except HashMismatch as error:
        raise click.ClickException(f"download refused: {error}") from None
    except OSError as error:
        raise click.ClickException(f"cannot reach {server_url}: {error}") from None


@main.group()
def token() -> None:
    """Write tokens: robots and people send one as 'Authorization: Bearer TOKEN'."""


def _tokens(data_dir: str | None):
    from kb.settings import Settings
    from kb.tokens import TokenRegistry

    settings = Settings.load({"data": data_dir} if data_dir else {})
    return TokenRegistry(settings.data)


@token.command("create")
@click.argument("name")
@click.option("--data", "data_dir", type=click.Path(file_okay=False), help="Data directory.")
def token_create(name: str, data_dir: str | None) -> None:
    """Make a token called NAME and print it, once; only its hash is stored."""
    click.echo(_tokens(data_dir).create(name))


@token.command("revoke")
@click.argument("name")
@click.option("--data", "data_dir", type=click.Path(file_okay=False), help="Data directory.")
def token_revoke(name: str, data_dir: str | None) -> None:
    """Revoke the token called NAME: requests with it are then refused (403)."""
    _tokens(data_dir).revoke(name)
    click.echo(f"revoked {name}")


@token.command("list")
@click.option("--data", "data_dir", type=click.Path(file_okay=False), help="Data directory.")
def token_list(data_dir: str | None) -> None:
    """List the tokens' names, when they were made and whether they are revoked."""
    for name, entry in sorted(_tokens(data_dir).names().items()):
        click.echo(f"{name}\t{entry['created']}\t{'revoked' if entry['revoked'] else 'active'}")


@main.command("build-octomap")
@click.argument("scans", nargs=-1, required=True, type=click.Path(exists=True, dir_okay=False))
@click.option("--resolution", required=True, type=float, help="Voxel edge, metres.")
@click.option("--max-range", type=float, default=-1.0, show_default=True,
              help="Longest ray, metres; negative for no limit.")
@click.option("--prob-hit", type=float, default=0.7, show_default=True)
@click.option("--prob-miss", type=float, default=0.4, show_default=True)
@click.option("--clamp-min", type=float, default=0.1192, show_default=True)
@click.option("--clamp-max", type=float, default=0.971, show_default=True)
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False),
              help="map.bt (occupancy, pruned) or map.ot (full log-odds).")
def build_octomap(scans: tuple[str, ...], resolution: float, max_range: float, prob_hit: float,
                  prob_miss: float, clamp_min: float, clamp_max: float, output: str) -> None:
    """Build an OctoMap from scans, as octomap's insertPointCloud (and graph2tree) does.

    SCANS are octomap ScanGraphs (.graph), scan logs (log2graph's text), PLY or PCD
    point clouds, optionally bzip2-compressed, inserted in order. A point cloud's
    sensor pose is read from SCAN.pose.json beside it
    ({"origin": [x, y, z], "orientation": [w, x, y, z]} or "rpy": [roll, pitch, yaw]),
    else a PCD's VIEWPOINT, else the origin.
    """
    import json
    from pathlib import Path

    from kb.mapping.scan_files import read_scan_file
    from kb.mapping.scans import SensorModel, encode_octomap, insert_scans
    from kb.settings import Settings

    file_format = Path(output).suffix.lstrip(".")
    if file_format not in ("bt", "ot"):
        raise click.BadParameter("the output must end in .bt or .ot", param_hint="-o")
    settings = Settings.load()
    model = SensorModel(prob_hit, prob_miss, clamp_min, clamp_max)
    loaded, points = [], 0
    for name in scans:
        sidecar = Path(name + ".pose.json")
        try:
            pose = json.loads(sidecar.read_text()) if sidecar.exists() else None
        except ValueError as error:
            raise click.ClickException(f"{sidecar} is not JSON: {error}") from None
        found = read_scan_file(Path(name).read_bytes(), pose=pose, name=name,
                               max_points=settings.scan_max_points - points,
                               max_bytes=settings.max_upload_bytes)
        points += sum(scan.point_count for scan in found)
        loaded += found
    tree = insert_scans(loaded, resolution, max_range=max_range, sensor_model=model,
                        max_voxels=settings.scan_max_voxels).octomap
    Path(output).write_bytes(encode_octomap(tree, file_format, model))
    click.echo(f"{output}: {len(loaded)} scans, {points} points, {tree.leaf_count} leaves "
               f"at {resolution} m")


def _read_robot(description: str, package_paths: tuple[str, ...], top_file: str | None,
                xacro_arguments: tuple[str, ...], base_iri: str | None = None):
    """The robot model of a description given on the command line: a URDF, xacro or SRDL
    file, a package folder or a package ZIP (``top_file`` inside it)."""
    from pathlib import Path

    from kb.robot.description import read_description_tree, read_robot_description
    from kb.robot.packages import PackageTree
    from kb.robot.xacro_expansion import parse_xacro_arguments

    path = Path(description)
    packages = {name: Path(folder) for name, folder in map(_package_path, package_paths)}
    arguments = parse_xacro_arguments(xacro_arguments)
    if path.is_dir():
        tree = PackageTree.from_folder(path)
        tree.packages.update(packages)
        return read_description_tree(tree, top_file, xacro_arguments=arguments, base_iri=base_iri)
    return read_robot_description(path.read_bytes(), path.name, source=path, package_paths=packages,
                                  top_file=top_file, xacro_arguments=arguments, base_iri=base_iri)


_DESCRIPTION_OPTIONS = (
    click.option("--package-path", "package_paths", multiple=True, metavar="NAME=DIR",
                 help="Folder of ROS package NAME, for package://NAME/... meshes and $(find NAME) "
                      "(repeatable; a xacro's own package is found by its package.xml)."),
    click.option("--file", "top_file", metavar="PATH",
                 help="With a package folder or ZIP: its top file, e.g. urdf/robot.urdf.xacro."),
    click.option("--arg", "xacro_arguments", multiple=True, metavar="NAME:=VALUE",
                 help="A xacro argument (repeatable)."),
)


def _description_options(command):
    for option in reversed(_DESCRIPTION_OPTIONS):
        command = option(command)
    return command


def _package_path(value: str) -> tuple[str, str]:
    name, sep, folder = value.partition("=")
    if not sep or not name or not folder:
        raise click.BadParameter(f"expected NAME=DIR, got {value!r}")
    return name, folder


@main.command("urdf2srdl")
@click.argument("urdf", type=click.Path(exists=True))
@click.option("-o", "--output", type=click.Path(dir_okay=False),
              help="Write the SRDL here (default: standard output).")
@click.option("--base-iri", help="Namespace of the robot's individuals "
                                 "(default http://knowrob.org/kb/ROBOT.owl#).")
@_description_options
def urdf2srdl(urdf: str, output: str | None, base_iri: str | None, package_paths: tuple[str, ...],
              top_file: str | None, xacro_arguments: tuple[str, ...]) -> None:
    """Convert a URDF (or a xacro, a package folder or ZIP) to SRDL (RDF/XML in KnowRob's vocabulary)."""
    from pathlib import Path

    from kb.robot.urdf import srdl_document

    model = _read_robot(urdf, package_paths, top_file, xacro_arguments, base_iri)
    srdl = srdl_document(model)
    for warning in model.warnings:
        click.echo(f"warning: {warning}", err=True)
    if output:
        Path(output).write_bytes(srdl)
    else:
        click.echo(srdl.decode("utf-8"), nl=False)


def _joint_value(value: str) -> tuple[str, float]:
    name, sep, number = value.partition("=")
    try:
        if not sep or not name:
            raise ValueError
        return name, float(number)
    except ValueError:
        raise click.BadParameter(f"expected NAME=VALUE with a number, got {value!r}") from None


@main.command("robot-info")
@click.argument("description", type=click.Path(exists=True))
@click.option("--laser", help="The base laser's link name or IRI (default: found from the description).")
@click.option("--joint", "joints", multiple=True, metavar="NAME=VALUE",
              help="A joint position in radians or metres (repeatable; others are 0).")
@_description_options
@click.option("--json", "as_json", is_flag=True,
              help="Print DESIGN.md's JSON object (the laser candidates go to standard error).")
def robot_info_command(description: str, laser: str | None, joints: tuple[str, ...],
                       package_paths: tuple[str, ...], top_file: str | None,
                       xacro_arguments: tuple[str, ...], as_json: bool) -> None:
    """Base laser and bounding box of a robot: a URDF, xacro or SRDL file, or a description
    package (a folder or a ZIP) with its meshes."""
    import json

    from kb.robot.description import robot_info

    model = _read_robot(description, package_paths, top_file, xacro_arguments)
    try:
        info = robot_info(model, laser=laser, joint_positions=dict(map(_joint_value, joints)))
    except RoboEarthError as error:
        for candidate in (error.details or {}).get("considered", []) if isinstance(error.details, dict) else []:
            click.echo(f"candidate: {_candidate_line(candidate)}", err=True)
        raise
    for warning in info.warnings:
        click.echo(f"warning: {warning}", err=True)
    if as_json:
        for candidate in info.laser_candidates:
            click.echo(f"candidate: {_candidate_line(candidate.to_json())}", err=True)
        click.echo(json.dumps(info.to_json()))
        return
    low, high = info.bounding_box_min, info.bounding_box_max
    click.echo(f"robot         {info.robot}")
    click.echo(f"base laser    {info.laser.link} ({info.laser.iri})")
    click.echo(f"laser height  {info.laser.height:.3f} m")
    click.echo("bounding box  x [{:.3f}, {:.3f}]  y [{:.3f}, {:.3f}]  z [{:.3f}, {:.3f}] m".format(
        low[0], high[0], low[1], high[1], low[2], high[2]))
    for candidate in info.laser_candidates:
        click.echo(f"candidate     {_candidate_line(candidate.to_json())}")


def _candidate_line(candidate: dict) -> str:
    height = "" if candidate["height"] is None else f" at {candidate['height']:.3f} m"
    return f"{candidate['link']}{height}: {'taken' if candidate['taken'] else 'left'}, {candidate['reason']}"


@main.command()
@click.argument("octomap", type=click.Path(exists=True, dir_okay=False))
@click.option("--height", type=float, metavar="Z",
              help="Localization map: the slice at height Z metres (octomap frame).")
@click.option("--min-z", type=float, metavar="A", help="Navigation map: band from A metres ...")
@click.option("--max-z", type=float, metavar="B", help="... up to (not including) B metres.")
@click.option("-o", "--output", "prefix", metavar="PREFIX",
              help="Write PREFIX.pgm (or .png) and PREFIX.yaml [default: the OctoMap's name "
                   "plus -localization or -navigation, in the current directory]. With both "
                   "maps, PREFIX-localization and PREFIX-navigation.")
@click.option("--threshold", type=float, metavar="P",
              help="Occupancy probability at or above which a leaf is occupied "
                   "[default: $ROBOEARTH_OCCUPANCY_THRESHOLD or 0.5].")
@click.option("--format", "image_format", type=click.Choice(["pgm", "png"]), default="pgm",
              show_default=True, help="Image format of the map.")
def extract(octomap: str, height: float | None, min_z: float | None, max_z: float | None,
            prefix: str | None, threshold: float | None, image_format: str) -> None:
    """Cut 2D map_server maps from an OctoMap (.bt or .ot).

    --height Z makes a localization map (the voxel layer at Z); --min-z A --max-z B a
    navigation map (every layer meeting [A, B) projected down). Give either or both.
    """
    from pathlib import Path

    from kb.mapping import grid
    from kb.mapping.octomap import read_octomap
    from kb.settings import Settings

    if (min_z is None) != (max_z is None):
        raise click.UsageError("--min-z and --max-z go together")
    if height is None and min_z is None:
        raise click.UsageError("give --height Z, or --min-z A --max-z B, or both")
    if threshold is None:
        threshold = Settings.load().occupancy_threshold
    source = Path(octomap)
    octree = read_octomap(source.read_bytes())
    maps = []
    if height is not None:
        maps.append(("localization", f"at z = {height:g} m", grid.localization_map(octree, height, threshold)))
    if min_z is not None:
        maps.append(("navigation", f"over z in [{min_z:g}, {max_z:g}) m",
                     grid.navigation_map(octree, min_z, max_z, threshold)))
    encode = grid.to_png if image_format == "png" else grid.to_pgm
    for kind, where, occupancy in maps:
        if prefix is None:
            base = Path(f"{source.stem}-{kind}")
        else:
            base = Path(f"{prefix}-{kind}" if len(maps) > 1 else prefix)
        image_path = base.with_name(f"{base.name}.{image_format}")
        yaml_path = base.with_name(f"{base.name}.yaml")
        image_path.write_bytes(encode(occupancy))
        yaml_path.write_bytes(grid.to_yaml(occupancy, image_path.name))
        counts = occupancy.counts()
        click.echo(f"wrote {image_path} and {yaml_path}: {kind} map {where}, "
                   f"{occupancy.cols} x {occupancy.rows} cells of {occupancy.resolution:g} m, "
                   f"origin ({occupancy.origin[0]:g}, {occupancy.origin[1]:g}); "
                   f"occupied {counts['occupied']}, free {counts['free']}, "
                   f"unknown {counts['unknown']}")


@main.command("validate")
@click.argument("files", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("--format", "output_format", type=click.Choice(["text", "json"]), default="text",
              show_default=True, help="text: one finding a line, for people; json: one array of reports.")
@click.option("--file", "top_file", metavar="PATH",
              help="With a package ZIP: its top file, e.g. urdf/robot.urdf.xacro.")
@click.option("--arg", "xacro_arguments", multiple=True, metavar="NAME:=VALUE",
              help="A xacro argument (repeatable).")
def validate_command(files: tuple[str, ...], output_format: str, top_file: str | None,
                     xacro_arguments: tuple[str, ...]) -> None:
    """Check robot descriptions (URDF or SRDL) for ontology authors.

    Exit status: 0 valid (warnings allowed), 1 errors found, 2 a file cannot be read as
    RDF or URDF at all.
    """
    import json
    from pathlib import Path

    from kb.robot.validate import validate_description
    from kb.robot.xacro_expansion import parse_xacro_arguments

    arguments = parse_xacro_arguments(xacro_arguments)
    results: list[dict] = []
    unreadable = errors = 0
    for name in files:
        try:
            report = validate_description(Path(name).read_bytes(), name, top_file=top_file,
                                          xacro_arguments=arguments)
        except (RoboEarthError, OSError) as error:
            unreadable += 1
            message = error.message if isinstance(error, RoboEarthError) else str(error)
            code = error.code if isinstance(error, RoboEarthError) else "unreadable_file"
            results.append({"file": name, "error": {"code": code, "message": message}})
            if output_format == "text":
                click.echo(f"{name}: cannot be read: {message}", err=True)
            continue
        errors += report.errors
        results.append(report.to_json())
        if output_format == "text":
            for finding in report.findings:
                subject = " ".join(part for part in (finding.individual, finding.property) if part)
                click.echo(f"{name}: {finding.severity} [{finding.check}] {subject}\n    {finding.message}")
            for candidate in report.laser_candidates:
                click.echo(f"{name}: laser candidate {_candidate_line(candidate)}")
            click.echo(f"{name}: {report.errors} error(s), {report.warnings} warning(s)")
    if output_format == "json":
        click.echo(json.dumps(results, indent=2))
    raise SystemExit(2 if unreadable else 1 if errors else 0)


@main.command("export")
@click.argument("folder", type=click.Path(file_okay=False))
@click.option("--data", "data_dir", type=click.Path(file_okay=False), help="Data directory.")
def export_command(folder: str, data_dir: str | None) -> None:
    """Write the whole knowledge base (N-Quads and the files) to an empty FOLDER."""
    from kb.transfer import export_knowledge

    with _knowledge_base(data_dir) as knowledge_base:
        manifest = export_knowledge(knowledge_base, folder)
    click.echo(f"exported {manifest['graphs']} graphs, {manifest['quads']} quads and "
               f"{len(manifest['files'])} files to {folder}")


@main.command("import")
@click.argument("folder", type=click.Path(exists=True, file_okay=False))
@click.option("--data", "data_dir", type=click.Path(file_okay=False), help="Data directory.")
def import_command(folder: str, data_dir: str | None) -> None:
    """Load an export FOLDER into the store ROBOEARTH_STORE names (graphs replaced whole)."""
    from kb.transfer import import_knowledge

    with _knowledge_base(data_dir) as knowledge_base:
        manifest = import_knowledge(knowledge_base, folder)
    click.echo(f"imported {manifest['graphs']} graphs, {manifest['quads']} quads and "
               f"{len(manifest['files'])} files from {folder}")


def _knowledge_base(data_dir: str | None):
    from contextlib import closing

    from kb.knowledge import KnowledgeBase
    from kb.settings import Settings

    return closing(KnowledgeBase(Settings.load({"data": data_dir} if data_dir else {})))


@main.command()
@click.option("--server", "server_url", required=True, metavar="URL", help="The map service, e.g. http://localhost:5000.")
@click.option("--environment", required=True, metavar="UID", help="The environment whose maps to fetch.")
@click.option("--robot", required=True, metavar="FILE|UID",
              help="A registered robot's uid, or its description: a URDF or SRDL file (attached to the "
                   "request), a xacro, a package folder or ZIP (registered first).")
@click.option("--joint", "joints", multiple=True, metavar="NAME=VALUE",
              help="A joint position in radians or metres (repeatable; others are 0).")
@click.option("--laser", help="The base laser's link name or IRI, for a robot with several.")
@click.option("--file", "top_file", metavar="PATH", help="With a package folder or ZIP: its top file.")
@click.option("--arg", "xacro_arguments", multiple=True, metavar="NAME:=VALUE", help="A xacro argument (repeatable).")
@click.option("--uid", help="The uid to register a description under (default: from its sha256).")
@click.option("--token", envvar="ROBOEARTH_TOKEN", help="Write token [default: $ROBOEARTH_TOKEN].")
@click.option("-o", "--output", "directory", required=True, type=click.Path(file_okay=False),
              help="Folder to write the maps' YAML and images into.")
def fetch(server_url: str, environment: str, robot: str, joints: tuple[str, ...], laser: str | None,
          top_file: str | None, xacro_arguments: tuple[str, ...], uid: str | None, token: str | None,
          directory: str) -> None:
    """Get a robot's maps of an environment as map_server files, every download checked.

    Registers or attaches the description if a file is given, asks for the maps, downloads
    each map's ZIP, checks it against the sha256 of its ETag and metadata, unpacks the
    YAML and image into the folder and prints the commands that load them in ROS.
    """
    import hashlib
    from pathlib import Path

    from kb.robot.xacro_expansion import parse_xacro_arguments
    from roboearth.client import Client, ServiceError, package_zip, top_in_folder_zip

    client = Client(server_url, token=token)
    positions = dict(map(_joint_value, joints))
    path = Path(robot)
    with _client_errors(server_url):
        srdl = robot_uid = None
        if path.exists():
            data = package_zip(path) if path.is_dir() else path.read_bytes()
            if path.is_dir():
                top_file = top_in_folder_zip(path, top_file)
            if path.is_dir() or data[:4] == b"PK\x03\x04" or path.name.endswith(".xacro"):
                robot_uid = uid or "robot-" + hashlib.sha256(data).hexdigest()[:16]
                try:
                    client.register_robot(robot_uid, data, path.name + (".zip" if path.is_dir() else ""),
                                          top_file=top_file, laser=laser, environment=environment,
                                          xacro_arguments=parse_xacro_arguments(xacro_arguments))
                    click.echo(f"registered robot {robot_uid}")
                except ServiceError as error:
                    if error.code != "robot_exists" or uid is not None:
                        raise
                    click.echo(f"robot {robot_uid} is registered already (same description)")
            else:
                srdl = data.decode("utf-8")
        else:
            robot_uid = robot
        fetched = client.maps_for(environment, Path(directory), robot=robot_uid, srdl=srdl, laser=laser,
                                  joint_positions=positions)
    answer = fetched.answer
    click.echo(f"robot {answer['robot']}: base laser {answer['laser']['link']} at {answer['laser']['height']:.3f} m")
    for warning in answer.get("warnings", []):
        click.echo(f"warning: {warning}", err=True)
    for entry in fetched.maps:
        use = "for localization (AMCL)" if entry.kind == "localization" else "for the costmaps"
        click.echo(f"{entry.kind} map {use}: {entry.yaml} and {entry.image} (sha256 checked)")
        click.echo(f"  ROS 2: ros2 run nav2_map_server map_server --ros-args -p yaml_filename:={entry.yaml.resolve()}")
        click.echo(f"  ROS 1: rosrun map_server map_server {entry.yaml.resolve()}")
