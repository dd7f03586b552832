"""The pipeline: config, the two stages, the ranking core, evaluation and the alpha sweep."""

from .config import PipelineConfig
from .core import FusionSettings, GalleryIndex, Pipeline, SearchResult
from .evaluate import EvalReport, SweepResult, evaluate, prepare, report_from, score, sweep_alpha
from .ranking import Candidates, Hit, Ranked, rank_candidates
from .robustness import RobustnessReport, evaluate_corruptions

__all__ = ["PipelineConfig", "Pipeline", "GalleryIndex", "Candidates", "Hit", "Ranked", "SearchResult",
           "FusionSettings", "rank_candidates", "EvalReport", "SweepResult", "evaluate", "prepare", "report_from",
           "score", "sweep_alpha", "RobustnessReport", "evaluate_corruptions"]
