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
    from werkzeug.serving import run_simple

    from server.app import create_app

    config = {"data": data_dir} if data_dir else {}
    app = create_app(config)
    knowledge_base = app.extensions["roboearth"]
    if demo:
        from kb.demo import seed_demo

        for added in seed_demo(knowledge_base):
            click.echo(f"demo: added {added}")
    click.echo(f"serving {knowledge_base.settings.data} on http://{host}:{port}/")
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
