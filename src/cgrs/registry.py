"""One registry per role (encoder, index, captioner, ...): backends are picked by name, their options
validated before anything is built.

A spec is ``name`` or ``name:argument`` (``hf:openai/clip-vit-base-patch32``); the argument is
passed to the factory as its first positional parameter. Each backend declares its options as an
``Options`` model (pydantic: unknown keys are errors, Literal enumerations, bounds), so flags, a
config file and Python calls are checked the same way, and ``Registry.validate`` checks a spec
without loading a model.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Callable, Generic, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, create_model, model_validator

from .errors import DataError, UnknownBackendError

T = TypeVar("T")

_NONE_TEXT = {"none", "null"}
_PYDANTIC_TEXT = {  # pydantic error types -> the phrase a user reads
    "int_parsing": "expected an integer", "int_type": "expected an integer", "int_from_float": "expected an integer",
    "float_parsing": "expected a number", "float_type": "expected a number",
    "bool_parsing": "expected true/false", "bool_type": "expected true/false",
    "string_type": "expected text", "dict_type": "expected a table", "list_type": "expected a list",
}


_BOUNDS = {"greater_than_equal": (">=", "ge"), "greater_than": (">", "gt"), "less_than_equal": ("<=", "le"),
           "less_than": ("<", "lt")}


class Options(BaseModel):
    """Base of every backend's options: unknown keys are errors, ``key-name`` means ``key_name``, and the
    text values of ``-O key=value`` flags convert to the field types ("none"/"null" is None where allowed).

    Example:
        >>> class IndexOptions(Options):
        ...     nprobe: int | None = None
        >>> IndexOptions(nprobe="8").nprobe
        8
    """

    model_config = ConfigDict(extra="forbid", protected_namespaces=())

    @model_validator(mode="before")
    @classmethod
    def _from_text(cls, data: Any) -> Any:
        if not isinstance(data, Mapping):
            return data
        out = {}
        for key, value in data.items():
            name = key.replace("-", "_") if isinstance(key, str) else key
            field = cls.model_fields.get(name)
            if (field is not None and isinstance(value, str) and value.strip().lower() in _NONE_TEXT
                    and _allows_none(field.annotation)):
                value = None
            out[name] = value
        return out


def _allows_none(hint: Any) -> bool:
    return hint is None or (typing.get_origin(hint) in (typing.Union, types.UnionType) and type(None) in typing.get_args(hint))


def _literals(hint: Any) -> list[Any]:
    """The values of the Literal(s) in ``hint`` (``Literal["a", "b"] | None`` -> ["a", "b"])."""
    if typing.get_origin(hint) is typing.Literal:
        return list(typing.get_args(hint))
    return [value for arg in typing.get_args(hint) for value in _literals(arg)]


def option_error(owner: str, options: type[BaseModel], exc: ValidationError, source: str | None = None) -> DataError:
    """One DataError line for the first problem of ``exc``: the backend, the option, what is allowed, the
    value given and where it came from."""
    error = exc.errors()[0]
    loc = error["loc"]
    # ("config", "str"): a union member's tag after the field name, not a nested key; ("exclude", 0) is one
    key = (str(loc[0]) if len(loc) > 1 and isinstance(loc[1], str) else ".".join(map(str, loc))) or None
    suffix = f" (from {source})" if source else ""
    by_name = {field.alias or name: field for name, field in options.model_fields.items()}
    if error["type"] == "extra_forbidden":
        return DataError(f"{owner}: unknown option {key!r}{suffix}; known: {', '.join(sorted(by_name)) or 'none'}")
    if error["type"] == "literal_error":
        field = by_name.get(error["loc"][0]) if error["loc"] else None
        allowed = ", ".join(repr(a) for a in _literals(field.annotation)) if field else ""
        text = f"expected one of {allowed or error['ctx'].get('expected', '')}"
    elif error["type"] in _PYDANTIC_TEXT:
        text = _PYDANTIC_TEXT[error["type"]]
    elif error["type"] in _BOUNDS:
        op, name = _BOUNDS[error["type"]]
        text = f"must be {op} {error['ctx'][name]}"
    elif error["type"] == "value_error":
        text = str(error["ctx"]["error"]) if "ctx" in error else error["msg"]
    else:
        text = error["msg"][0].lower() + error["msg"][1:]
    where_key = f" option {key}" if key else ""
    # the value is echoed except for a validator's own message (it may be refusing a secret, e.g. an API key)
    echo = key and "input" in error and not isinstance(error["input"], Mapping) and error["type"] != "value_error"
    given = f", got {error['input']!r}" if echo else ""
    return DataError(f"{owner}{where_key}: {text}{given}{suffix}")


def validate_options(options: type[BaseModel], values: Mapping[str, Any], owner: str, source: str | None = None) -> BaseModel:
    """``options(**values)``, a validation error turned into one DataError line (see ``option_error``)."""
    try:
        return options.model_validate(dict(values))
    except ValidationError as exc:
        raise option_error(owner, options, exc, source) from None


@functools.cache
def dataclass_options(cls: type) -> type[Options]:
    """An ``Options`` model with the fields (types and defaults) of the dataclass ``cls``, so a plain config
    dataclass (a trainer's) is checked by the same mechanism as the backends' options; dump it with
    ``model_dump(by_alias=True)`` to get the dataclass's field names back.

    Example:
        >>> from dataclasses import dataclass
        >>> @dataclass
        ... class Train:
        ...     epochs: int = 3
        >>> dataclass_options(Train)(epochs="5").epochs
        5
    """
    hints = typing.get_type_hints(cls)
    fields = {}
    for item in dataclasses.fields(cls):
        if not item.init:
            continue
        # a name pydantic keeps for itself (``model_config``) becomes ``<name>_`` with the name as its alias
        name, alias = (f"{item.name}_", item.name) if item.name.startswith("model_") or hasattr(BaseModel, item.name) \
            else (item.name, None)
        if item.default is not dataclasses.MISSING:
            default = Field(item.default, alias=alias)
        elif item.default_factory is not dataclasses.MISSING:
            default = Field(default_factory=item.default_factory, alias=alias)
        else:
            default = Field(..., alias=alias)
        fields[name] = (hints[item.name], default)
    return create_model(f"{cls.__name__}Options", __base__=Options, __doc__=cls.__doc__, **fields)


@dataclass(frozen=True)
class Backend:
    """A registered backend: its factory, a help line, its options model and what its argument is
    (``None``: it takes none)."""

    name: str
    factory: Callable[..., Any]
    help: str
    options: type[BaseModel] | None
    argument: str | None
    required: bool
    detect: Callable[[Any], bool] | None = None


class Registry(Generic[T]):
    """Maps backend names to factories (with their option models) for one role.

    Example:
        >>> widgets: Registry[dict] = Registry("widget")
        >>> @widgets.register("echo", options=Options)
        ... def echo(argument=None, **options):
        ...     return {"argument": argument, **options}
        >>> widgets.create("echo:x")
        {'argument': 'x'}
    """

    def __init__(self, role: str) -> None:
        self.role = role
        self._backends: dict[str, Backend] = {}

    def register(self, name: str, help: str = "", options: type[BaseModel] | None = None,
                 argument: str | None = "argument", required: bool = False,
                 detect: Callable[[Any], bool] | None = None) -> Callable[[Callable[..., T]], Callable[..., T]]:
        """Decorator registering a factory under ``name``.

        Args:
            name: the spec's name part.
            help: one line for ``--help`` and docs (default: the factory's first docstring line).
            options: the keyword options the factory takes, as an ``Options`` model; None: not checked.
            argument: what ``name:<argument>`` names (shown in errors); None when the backend takes none.
            required: whether the argument must be given.
            detect: a predicate saying whether this backend handles a given input (``Registry.detect``).
        Returns:
            the decorator (it returns the factory unchanged).
        """
        def decorator(factory: Callable[..., T]) -> Callable[..., T]:
            if name in self._backends:
                raise ValueError(f"{self.role} backend {name!r} registered twice")
            text = help or (factory.__doc__ or "").strip().split("\n")[0]
            self._backends[name] = Backend(name, factory, text, options, argument, required, detect)
            return factory

        return decorator

    def names(self) -> list[str]:
        return sorted(self._backends)

    def detect(self, value: Any) -> str | None:
        """The first backend (in registration order) whose ``detect`` accepts ``value``; None if none does."""
        return next((b.name for b in self._backends.values() if b.detect is not None and b.detect(value)), None)

    def describe(self) -> dict[str, str]:
        return {name: self._backends[name].help for name in self.names()}

    def backend(self, spec: str, source: str | None = None) -> Backend:
        """The backend ``spec`` names; an unknown name raises with the known ones listed."""
        name, _ = self.split(spec)
        found = self._backends.get(name)
        if found is None:
            raise UnknownBackendError(f"unknown {self.role} backend {spec!r}; known: {', '.join(self.names()) or 'none'}"
                                      f"{f' (from {source})' if source else ''}")
        return found

    @staticmethod
    def split(spec: str) -> tuple[str, str | None]:
        name, sep, arg = spec.partition(":")
        return name.strip(), (arg if sep else None)

    def validate(self, spec: str, options: Mapping[str, Any] | None = None, source: str | None = None,
                 context: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """Check name, argument and options of ``spec`` without building anything (no model loads).

        Args:
            spec: ``name`` or ``name:argument``.
            options: keyword options for the factory (text values convert to the declared types).
            source: where the values came from, for the message ("config file cgrs.toml", "flags").
            context: pipeline-wide values (``device``, ``prompt``, ``cache_dir``) given to the backends whose
                options declare them, unless the options set them.
        Returns:
            the options that were given (context included), typed.
        Raises:
            UnknownBackendError for an unknown name, DataError (one line) for a bad argument or option.
        Example:
            >>> from cgrs.encoders import ENCODERS
            >>> ENCODERS.validate("lite", {"device": "cpu"})
            {'device': 'cpu'}
        """
        checked = self._check(spec, options, source, context)[2]
        return checked if isinstance(checked, dict) else checked.model_dump(exclude_unset=True)

    def _check(self, spec: str, options: Mapping[str, Any] | None, source: str | None,
               context: Mapping[str, Any] | None) -> tuple[Backend, str | None, BaseModel | dict[str, Any]]:
        backend = self.backend(spec, source)
        _, arg = self.split(spec)
        owner = f"{self.role} {backend.name!r}"
        suffix = f" (from {source})" if source else ""
        if backend.argument is None and arg is not None:
            raise DataError(f"{owner} takes no argument, got {spec!r}{suffix}; use {backend.name!r}")
        if backend.required and not arg:
            raise DataError(f"{owner} needs a {backend.argument}: {backend.name}:<{backend.argument}>{suffix}")
        values = dict(options or {})
        if backend.options is None:
            return backend, arg, values
        declared = backend.options.model_fields
        values.update({k: v for k, v in (context or {}).items() if k in declared and k not in values and v is not None})
        return backend, arg, validate_options(backend.options, values, owner, source)

    def create(self, spec: str, source: str | None = None, *, context: Mapping[str, Any] | None = None,
               objects: Mapping[str, Any] | None = None, **options: Any) -> T:
        """Validate (see ``validate``), then build the backend that ``spec`` names: a factory with an ``options``
        parameter gets the validated model itself, a class its fields as keywords (declared once, checked once).

        ``objects``: components already built that the factory takes as keywords besides its options (the
        pipeline's stage-1 encoder for ``retrieval``, see ``cgrs.factory.build_captioner``); passed as they
        are, never validated, and not options: no config file or flag can set them.

        Example:
            >>> from cgrs.index import INDEXES
            >>> INDEXES.create("faiss-ivf", nprobe="8").nprobe
            8
        """
        backend, arg, checked = self._check(spec, options, source, context)
        if isinstance(checked, BaseModel):
            param = inspect.signature(backend.factory).parameters.get("options")
            if param is not None and param.kind is not param.VAR_KEYWORD:  # a factory taking the model itself
                return backend.factory(arg, options=checked, **(objects or {}))
            checked = checked.model_dump(exclude_unset=True)   # a class's keyword constructor
        checked.update(objects or {})
        return backend.factory(arg, **checked) if arg is not None else backend.factory(**checked)


def parse_key_values(pairs: list[str] | tuple[str, ...] | None, flag: str = "--captioner-option") -> dict[str, str]:
    """``["max_tokens=128", "rpm=500"]`` -> ``{"max_tokens": "128", "rpm": "500"}`` (values stay text: the
    backend's options model converts them)."""
    out: dict[str, str] = {}
    for pair in pairs or ():
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise DataError(f"{flag} {pair!r}: expected KEY=VALUE")
        out[key.strip().replace("-", "_")] = value.strip()
    return out


def import_backends(package: str, modules: list[str] | tuple[str, ...]) -> None:
    """Import each backend module of ``package`` so that it registers itself (a missing one is an error)."""
    import importlib

    for module in modules:
        importlib.import_module(f"{package}.{module}")
