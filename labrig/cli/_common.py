"""Checks shared by several commands."""

from __future__ import annotations

from pathlib import Path

import click


def refuse_busy_folder(out: Path, option: str = "--out") -> None:
    """A usage error (exit 2) when ``out`` exists and is not empty: labrig never writes over work."""
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise click.UsageError(f"{out} exists and is not empty: choose a new {option} folder")
