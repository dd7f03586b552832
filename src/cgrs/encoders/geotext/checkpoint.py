"""Reading and writing GeoText-1652 checkpoints without unpickling arbitrary code.

The official training code saves ``{'model', 'optimizer', 'lr_scheduler', 'config', 'epoch'}``
where ``config`` is the ruamel.yaml round-trip object of ``re_bbox.yaml``; the eval path also
accepts a bare state dict. ``torch.load(weights_only=True)`` refuses the ruamel types, and even
with them allow-listed it cannot rebuild a list subclass (``CommentedSeq``: "Can only append to
lists"). So reading goes:

1. ``weights_only=True`` with inert stand-ins allow-listed under the ruamel class names
   (``torch.serialization.safe_globals``): bare state dicts, our own checkpoints, configs without lists;
2. otherwise a restricted unpickler whose allow-list is torch's weights-only list plus the same
   inert stand-ins; any other global is refused, naming it;
3. ``trust_checkpoint=True`` (an encoder/rescorer option, ``GeoTextTrainConfig.trust_checkpoint``)
   unpickles with ``weights_only=False``:
   only for a file from a trusted source, and only when asked.

The ruamel config comes back as plain dicts, lists and numbers (``Checkpoint.config``).
"""

from __future__ import annotations

import pickle
import types
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import torch
from torch._weights_only_unpickler import _get_allowed_globals

from ...errors import ModelLoadError
from ...io import atomic_write
from .config import GeoTextConfig

FORMAT = "cgrs-geotext/1"
# Buffers rebuilt identically by construction: a file without them still loads.
DERIVED_BUFFERS = ("relative_position_index", "attn_mask", "position_ids")
TRUST_HINT = ("to unpickle it with weights_only=False, only if the file comes from a source you trust, pass "
              "trust_checkpoint=True (config file: trust_checkpoint = true under [encoder_options] / "
              "[rescorer_options]; cgrs train: --set trust_checkpoint=true)")


def _keep_nothing(self: Any, *args: Any, **kwargs: Any) -> None:
    """``__setstate__`` (and ``__init__``) of the stand-ins: comments, line numbers, formatting are dropped."""


class _YamlMap(dict):
    __setstate__ = _keep_nothing


class _YamlSeq(list):
    __setstate__ = _keep_nothing


def _scalar(base: type) -> type:
    """A ``base`` subclass standing in for ruamel's scalars, which pickle extra constructor arguments."""
    return type(f"_Yaml{base.__name__.title()}", (base,), {"__module__": __name__, "__setstate__": _keep_nothing,
                                                          "__new__": lambda cls, *args, **kwargs: base.__new__(cls, *args[:1])})


_YamlFloat, _YamlInt, _YamlStr = _scalar(float), _scalar(int), _scalar(str)


class _YamlInert:
    """Stands in for ruamel's comment/format/mark objects: keeps nothing, runs nothing."""

    def __new__(cls, *args: Any, **kwargs: Any) -> _YamlInert:
        return object.__new__(cls)

    __init__ = __setstate__ = _keep_nothing


_RUAMEL = {  # stand-in -> the ruamel.yaml names it replaces
    _YamlMap: "comments.CommentedMap comments.CommentedOrderedMap comments.CommentedKeyMap",
    _YamlSeq: "comments.CommentedSeq comments.CommentedKeySeq comments.CommentedSet",
    _YamlFloat: "scalarfloat.ScalarFloat scalarfloat.ExponentialFloat scalarfloat.ExponentialCapsFloat",
    _YamlInt: "scalarint.ScalarInt scalarint.BinaryInt scalarint.OctalInt scalarint.HexInt scalarint.HexCapsInt "
              "scalarint.DecimalInt scalarbool.ScalarBoolean",
    _YamlStr: "scalarstring.ScalarString scalarstring.LiteralScalarString scalarstring.FoldedScalarString "
              "scalarstring.SingleQuotedScalarString scalarstring.DoubleQuotedScalarString scalarstring.PlainScalarString",
    _YamlInert: "comments.Comment comments.Format comments.LineCol comments.Tag comments.TaggedScalar anchor.Anchor "
                "tokens.CommentToken error.FileMark error.StringMark error.StreamMark error.CommentMark tag.Tag",
}
# one inert class per name (named like ruamel's); the containers and scalars are shared
STAND_INS = {f"ruamel.yaml.{qual}": type(qual.split(".")[1], (cls,), {"__module__": __name__}) if cls is _YamlInert else cls
             for cls, quals in _RUAMEL.items() for qual in quals.split()}


class RefusedGlobal(pickle.UnpicklingError):
    def __init__(self, name: str) -> None:
        super().__init__(f"global {name} is not allow-listed")
        self.name = name


class _RestrictedUnpickler(pickle.Unpickler):
    allowed: dict[str, Any] = {}

    def find_class(self, module: str, name: str) -> Any:
        full = f"{module}.{name}"
        if module == "__builtin__":
            full = f"builtins.{name}"
        found = self.allowed.get(full, STAND_INS.get(full))
        if found is None:
            raise RefusedGlobal(full)
        return found


def _restricted_pickle_module() -> types.ModuleType:
    module = types.ModuleType("cgrs_restricted_pickle")
    _RestrictedUnpickler.allowed = dict(_get_allowed_globals())   # torch's own weights-only allow-list
    module.Unpickler = _RestrictedUnpickler
    module.load = lambda file, **kw: _RestrictedUnpickler(file, **kw).load()
    module.__dict__["UnpicklingError"] = pickle.UnpicklingError
    return module


def plain(value: Any) -> Any:
    """Stand-in containers and scalars -> dict / list / float / int / str, recursively."""
    if isinstance(value, Mapping):
        return {plain(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)) and not isinstance(value, torch.Size):
        return [plain(v) for v in value]
    if isinstance(value, _YamlInert):
        return None
    if isinstance(value, bool):
        return value
    for kind in (int, float, str):
        if isinstance(value, kind) and type(value) is not kind:
            return kind(value)
    return value


def read_file(path: str | Path, trust_checkpoint: bool = False) -> Any:
    """The unpickled object of a torch checkpoint file, by the safe route (see the module docstring)."""
    file = Path(path)
    if not file.is_file():
        raise ModelLoadError(f"GeoText checkpoint not found: {file}")
    try:
        if trust_checkpoint:
            return torch.load(file, map_location="cpu", weights_only=False)
        try:
            with torch.serialization.safe_globals([(cls, name) for name, cls in STAND_INS.items()]):
                return torch.load(file, map_location="cpu", weights_only=True)
        except pickle.UnpicklingError:
            pass  # e.g. a ruamel CommentedSeq in the config: try the restricted unpickler
        return torch.load(file, map_location="cpu", weights_only=False, pickle_module=_restricted_pickle_module())
    except RefusedGlobal as exc:
        raise ModelLoadError(
            f"checkpoint {file} refers to {exc.name}, which is not on the allow-list of a weights-only load "
            f"(tensors, plain containers, the ruamel.yaml config types); {TRUST_HINT}") from exc
    except Exception as exc:
        raise ModelLoadError(f"cannot read checkpoint {file}: {exc}") from exc


@dataclass
class Checkpoint:
    """A state dict and what came with it."""

    state_dict: dict[str, torch.Tensor]
    geotext_config: GeoTextConfig | None = None      # set for checkpoints this project wrote
    config: dict[str, Any] = field(default_factory=dict)   # the official ruamel config, as plain values
    extra: dict[str, Any] = field(default_factory=dict)


def load_checkpoint(path: str | Path, trust_checkpoint: bool = False) -> Checkpoint:
    """Read an official checkpoint (training dict or bare state dict) or one of ours."""
    file = Path(path)
    obj = read_file(file, trust_checkpoint)
    if not isinstance(obj, Mapping):
        raise ModelLoadError(f"checkpoint {file} holds a {type(obj).__name__}, not a state dict or a dict with 'model'")
    state = obj["model"] if "model" in obj else obj
    if not isinstance(state, Mapping) or not state:
        raise ModelLoadError(f"checkpoint {file}: 'model' is not a non-empty state dict")
    bad = [k for k, v in state.items() if not isinstance(k, str) or not isinstance(v, torch.Tensor)]
    if bad:
        raise ModelLoadError(f"checkpoint {file}: entry {bad[0]!r} of the state dict is not a named tensor")
    state = dict(state)
    if all(k.startswith("module.") for k in state):  # saved from a DistributedDataParallel wrapper
        state = {k[len("module."):]: v for k, v in state.items()}
    geotext_config = None
    if isinstance(obj.get("geotext_config"), Mapping):
        try:
            geotext_config = GeoTextConfig.from_dict(plain(obj["geotext_config"]))
        except (TypeError, ValueError) as exc:
            raise ModelLoadError(f"checkpoint {file}: bad 'geotext_config': {exc}") from exc
    config = plain(obj.get("config")) if isinstance(obj.get("config"), Mapping) else {}
    extra = {k: v for k, v in obj.items() if k not in ("model", "geotext_config", "config")} if "model" in obj else {}
    return Checkpoint(state, geotext_config, config, extra)


def load_into(model: torch.nn.Module, state: Mapping[str, torch.Tensor], source: str = "checkpoint") -> None:
    """Load exactly: every parameter and buffer present with its shape (strict), except the derived buffers
    (rebuilt by construction, so the load is still exact); a ModelLoadError names every mismatch."""
    expected = model.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    shapes = [f"{k}: file {tuple(state[k].shape)} vs model {tuple(v.shape)}"
              for k, v in expected.items() if k in state and tuple(state[k].shape) != tuple(v.shape)]
    derived = [k for k in missing if k.rsplit(".", 1)[-1] in DERIVED_BUFFERS]
    missing = [k for k in missing if k not in derived]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing keys (e.g. {', '.join(missing[:3])})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected keys (e.g. {', '.join(unexpected[:3])})")
        if shapes:
            parts.append(f"{len(shapes)} shape mismatches (e.g. {'; '.join(shapes[:3])})")
        raise ModelLoadError(f"{source} does not match the GeoText-1652 architecture: {'; '.join(parts)}")
    model.load_state_dict(state, strict=not derived)


def save_checkpoint(path: str | Path, model: torch.nn.Module, config: GeoTextConfig, **extra: Any) -> Path:
    """Write ``{'model', 'geotext_config', 'format', **extra}`` atomically (temp file, then rename).
    Everything but tensors is plain Python, so it reads back with ``weights_only=True``."""
    state = {"model": model.state_dict(), "geotext_config": config.to_dict(), "format": FORMAT, **extra}
    return atomic_write(path, lambda handle: torch.save(state, handle))
