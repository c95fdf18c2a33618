"""The ``roboearth`` command line."""

from __future__ import annotations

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


def _package_path(value: str) -> tuple[str, str]:
    name, sep, folder = value.partition("=")
    if not sep or not name or not folder:
        raise click.BadParameter(f"expected NAME=DIR, got {value!r}")
    return name, folder


@main.command("urdf2srdl")
@click.argument("urdf", type=click.Path(exists=True, dir_okay=False))
@click.option("-o", "--output", type=click.Path(dir_okay=False),
              help="Write the SRDL here (default: standard output).")
@click.option("--base-iri", help="Namespace of the robot's individuals "
                                 "(default http://knowrob.org/kb/ROBOT.owl#).")
@click.option("--package-path", "package_paths", multiple=True, metavar="NAME=DIR",
              help="Folder of ROS package NAME, for package://NAME/... meshes (repeatable).")
def urdf2srdl(urdf: str, output: str | None, base_iri: str | None, package_paths: tuple[str, ...]) -> None:
    """Convert a URDF to SRDL (RDF/XML in KnowRob's vocabulary)."""
    from pathlib import Path

    from kb.robot.urdf import urdf_to_srdl

    packages = {name: Path(folder) for name, folder in map(_package_path, package_paths)}
    path = Path(urdf)
    srdl, model = urdf_to_srdl(path.read_bytes(), source=path, package_paths=packages, base_iri=base_iri)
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
@click.argument("description", type=click.Path(exists=True, dir_okay=False))
@click.option("--laser", help="The base laser's link name or IRI (default: found from the description).")
@click.option("--joint", "joints", multiple=True, metavar="NAME=VALUE",
              help="A joint position in radians or metres (repeatable; others are 0).")
@click.option("--package-path", "package_paths", multiple=True, metavar="NAME=DIR",
              help="Folder of ROS package NAME, for a URDF's package://NAME/... meshes.")
@click.option("--json", "as_json", is_flag=True, help="Print DESIGN.md's JSON object.")
def robot_info_command(description: str, laser: str | None, joints: tuple[str, ...],
                       package_paths: tuple[str, ...], as_json: bool) -> None:
    """Base laser and bounding box of a robot described by a URDF or an SRDL file."""
    import json
    from pathlib import Path

    from kb.robot.description import read_robot_description, robot_info

    path = Path(description)
    packages = {name: Path(folder) for name, folder in map(_package_path, package_paths)}
    model = read_robot_description(path.read_bytes(), path.name, source=path, package_paths=packages)
    info = robot_info(model, laser=laser, joint_positions=dict(map(_joint_value, joints)))
    for warning in info.warnings:
        click.echo(f"warning: {warning}", err=True)
    if as_json:
        click.echo(json.dumps(info.to_json()))
        return
    low, high = info.bounding_box_min, info.bounding_box_max
    click.echo(f"robot         {info.robot}")
    click.echo(f"base laser    {info.laser.link} ({info.laser.iri})")
    click.echo(f"laser height  {info.laser.height:.3f} m")
    click.echo("bounding box  x [{:.3f}, {:.3f}]  y [{:.3f}, {:.3f}]  z [{:.3f}, {:.3f}] m".format(
        low[0], high[0], low[1], high[1], low[2], high[2]))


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
def validate_command(files: tuple[str, ...], output_format: str) -> None:
    """Check robot descriptions (URDF or SRDL) for ontology authors.

    Exit status: 0 valid (warnings allowed), 1 errors found, 2 a file cannot be read as
    RDF or URDF at all.
    """
    import json
    from pathlib import Path

    from kb.robot.validate import validate_description

    results: list[dict] = []
    unreadable = errors = 0
    for name in files:
        try:
            report = validate_description(Path(name).read_bytes(), name)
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
