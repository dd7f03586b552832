"""The pipeline: config, the two stages over the ranking core (``cgrs.fusion``), evaluation, the alpha sweep
and calibration."""

from ..fusion import Candidates, FusionSettings, Hit, Ranked, rank_candidates
from .config import PipelineConfig
from .core import GalleryIndex, Pipeline, SearchResult
from .evaluate import EvalReport, SweepResult, calibrate, evaluate, prepare, report_from, score, sweep_alpha
from .robustness import RobustnessReport, evaluate_corruptions

__all__ = ["PipelineConfig", "Pipeline", "GalleryIndex", "Candidates", "Hit", "Ranked", "SearchResult",
           "FusionSettings", "rank_candidates", "EvalReport", "SweepResult", "calibrate", "evaluate", "prepare",
           "report_from", "score", "sweep_alpha", "RobustnessReport", "evaluate_corruptions"]
