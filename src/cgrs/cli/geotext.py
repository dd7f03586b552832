"""RoboSense Track 4 commands: ``cgrs submit`` (rank, write, validate, zip) and ``cgrs validate-submission``.

Training the GeoText baseline is ``cgrs train --model geotext`` (``cgrs.training.geotext``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from ..data import read_image_folder
from ..data.readers import read_queries_file
from ..errors import DataError
from ..submit import TOP_K, check_submission_inputs, make_submission, rank_queries, validate_submission
from .app import app
from .common import check_output_dir, open_pipeline, out, pipeline_flags, progress_bars

StageOpt = Annotated[str, typer.Option("--stage", help="final: caption-reranked; coarse: stage 1 (plus the rescorer if set)")]


@app.command()
@pipeline_flags
def submit(flags: dict, data: Annotated[Path, typer.Option("--data", "-d", help="Track 4 image folder (image_<hex>.jpeg)")],
           queries: Annotated[Path, typer.Option("--queries", help="queries file: q_00001<TAB>text per line")],
           output: Annotated[Path, typer.Option("--output", "-o", help="folder for submission.txt and submission.zip")] = Path("submission"),
           stage: StageOpt = "final") -> None:
    """Rank the gallery for every query and write the validated submission.txt and submission.zip."""
    check_output_dir(output, "--output")
    listed = read_image_folder(data, queries)  # names and query ids checked before any model loads
    query_ids, names = [q.query_id for q in listed.queries], [Path(i.image_id).name for i in listed.images]
    check_submission_inputs(query_ids, names, TOP_K, queries, data)
    pipe = open_pipeline(flags)
    if stage == "final" and pipe.config.top_k < TOP_K:
        raise DataError(f"--top-k {pipe.config.top_k}: the reranked list must hold the {TOP_K} images of a line")
    with progress_bars() as bars:
        ranked = rank_queries(pipe, listed, stage, TOP_K, bars)
    txt, archive = make_submission(list(zip(query_ids, ranked)), output, query_ids, names)
    pipe.close()
    out.print(f"wrote {txt} ({len(query_ids)} queries, stage {stage}, encoder {pipe.encoder.id}) and {archive}")


@app.command("validate-submission")
def validate(submission: Annotated[Path, typer.Argument(help="submission.txt to check")],
             queries: Annotated[Optional[Path], typer.Option("--queries", help="queries file: every query must have a line")] = None,
             data: Annotated[Optional[Path], typer.Option("--data", "-d", help="image folder: every id must be one of its images")] = None) -> None:
    """Check a submission.txt against the Track 4 format (and the queries file and gallery, if given)."""
    expected = [q.query_id for q in read_queries_file(queries)] if queries else None
    gallery = [Path(i.image_id).name for i in read_image_folder(data).images] if data else None
    check = validate_submission(submission, expected, gallery)
    out.print(f"{submission}: valid ({len(check)} queries)")
