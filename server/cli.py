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
    import signal
    import sys

    from werkzeug.serving import run_simple

    from server.app import create_app

    config = {"data": data_dir} if data_dir else {}
    app = create_app(config)
    click.echo(f"serving {app.extensions['roboearth'].settings.data} on http://{host}:{port}/")
    # SIGTERM (a service manager, a test) exits through Python, so the knowledge base is
    # closed (see create_app) and its query workers end with the server.
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(0))
    run_simple(host, port, app, threaded=True)
