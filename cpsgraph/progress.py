"""The progress bar of long runs (rich, on stderr); disabled bars cost nothing."""

from __future__ import annotations

import os

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn


def progress_bar(enabled: bool | None = None) -> Progress:
    """A transient bar on stderr; ``None`` = only when stderr is a terminal (never in tests or CI logs)."""
    if enabled is None:
        enabled = os.isatty(2)
    return Progress(
        TextColumn("{task.description}", style="bold", markup=False),  # a name may hold "[/]": text, not markup
        BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
        console=Console(stderr=True), transient=True, disable=not enabled,
    )
