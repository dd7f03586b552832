"""Where the gallery stages run (registry ``EXECUTORS``): ``local`` (this process) or ``ray`` (a Ray cluster).

Both fill the same embedding store and caption store with the same results; only the driver writes
to the stores (see ``cgrs.executors.ray_executor`` and docs/scale.md for why).
"""

from . import local as _local  # noqa: F401  (registers "local")
from . import ray_executor as _ray  # noqa: F401  (registers "ray"; imports ray only when used)
from .base import EXECUTORS, Executor, build_executor, validate_executor

__all__ = ["EXECUTORS", "Executor", "build_executor", "validate_executor"]
