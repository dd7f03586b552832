"""A self-contained HTML report people look at: sample queries with their coarse and reranked top-5 as
thumbnails (the caption that moved each image, its scores, the relevant images marked, as the paper's
qualitative figure), recall of both directions, recall@K curves, per-class recall, the alpha sweep and
the timings; and every other PNG cgrs draws (``plots``).

``ReportData`` is plain data any ranking code can fill; ``report_from_prepared`` fills it from
``cgrs.pipeline.evaluate.prepare()``'s output; ``write_report`` writes the folder (``index.html``, PNGs,
JPEG thumbnails; no script, no network, no absolute path).
"""

from .build import report_data_from_prepared, report_from_prepared, sweep_for, write_evaluation_report
from .html import write_report
from .model import QueryExample, RankedImage, ReportData

__all__ = ["QueryExample", "RankedImage", "ReportData", "report_data_from_prepared", "report_from_prepared",
           "sweep_for", "write_evaluation_report", "write_report"]
