"""The typer application objects; command modules register on them."""

import typer

app = typer.Typer(
    name="cgrs",
    help="Caption-guided text-to-image retrieval: stage-1 dual-encoder search, stage-2 caption reranking.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
captions_app = typer.Typer(help="Inspect, export, import, check and repair the caption store.", no_args_is_help=True)
app.add_typer(captions_app, name="captions")
