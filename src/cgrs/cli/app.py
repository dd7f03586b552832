"""The typer application objects; command modules register on them."""

from typing import Annotated

import typer

# help texts are plain text (no rich markup: "[pipeline]" stays as written)
app = typer.Typer(
    name="cgrs",
    help="Caption-guided text-to-image retrieval: stage-1 dual-encoder search, stage-2 caption reranking.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
    rich_markup_mode=None,
)
captions_app = typer.Typer(help="Inspect, export, import, check and repair the caption store.", no_args_is_help=True,
                           rich_markup_mode=None)
app.add_typer(captions_app, name="captions")


def _version(show: bool) -> None:
    if show:
        from .. import __version__

        print(f"cgrs {__version__}")
        raise typer.Exit()


@app.callback()
def _main(version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                                help="print the version and exit")] = False) -> None:
    """Caption-guided text-to-image retrieval: stage-1 dual-encoder search, stage-2 caption reranking."""
