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
def serve(data_dir: str | None, host: str, port: int) -> None:
    """Run the web service on its embedded on-disk store (one process, threads)."""
    from werkzeug.serving import run_simple

    from server.app import create_app

    config = {"data": data_dir} if data_dir else {}
    app = create_app(config)
    click.echo(f"serving {app.extensions['roboearth'].settings.data} on http://{host}:{port}/")
    run_simple(host, port, app, threaded=True)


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

    from kb import grid
    from kb.octomap import read_octomap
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
