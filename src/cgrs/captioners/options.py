"""Kept only for ``cgrs.cli.core``'s import of ``parse_key_values`` (now in ``cgrs.registry``); option
conversion and checking is the backends' ``Options`` models. Delete once that import is moved."""

from ..registry import parse_key_values

__all__ = ["parse_key_values"]
