"""Shared bits of the benchmarks: machine description and writing a results section."""

from __future__ import annotations

import datetime as _dt
import os
import platform
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
REPO = Path(__file__).resolve().parents[1]


def ucm_split_args(description: str | None):
    """``--data`` (a captions JSONL folder, default ../shared/data/ucm_captions) and ``--split`` (default val)."""
    import argparse

    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "ucm_captions")
    parser.add_argument("--split", default="val")
    return parser.parse_args()


def machine() -> str:
    from cgrs.cpu import cpu_info

    cpu = cpu_info().model
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return f"{os.cpu_count()} cores ({cpu}), Python {platform.python_version()}, load average {load:.2f} at start"


def stamp() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")


def write_section(name: str, title: str, body: str) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.md"
    path.write_text(f"## {title}\n\nMachine: {machine()}. Date: {stamp()}.\n\n{body.strip()}\n")
    return path
