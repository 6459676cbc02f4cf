"""The command line every seed study shares: seeds, the experiments folder, its markdown table and raw JSON."""

from __future__ import annotations

import argparse
from pathlib import Path

from cpsgraph.io.atomic import atomic_write_json, atomic_write_text


def seed_study_parser(doc: str, seeds: int, out: Path) -> argparse.ArgumentParser:
    """``--seeds``, ``--experiments-dir``, ``--out`` (the markdown table), ``--json``, ``--workers``."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=seeds)
    parser.add_argument("--experiments-dir", type=Path, default=Path("experiments"))
    parser.add_argument("--out", type=Path, default=out)
    parser.add_argument("--json", type=Path, default=None, help="also write the raw statistics here")
    parser.add_argument("--workers", type=int, default=2)
    return parser


def write_study(args: argparse.Namespace, text: str, results: dict) -> None:
    """The table to ``--out`` (and the statistics to ``--json``), each whole or not at all; the table to stdout."""
    atomic_write_text(args.out, text)
    if args.json:
        atomic_write_json(args.json, results)
    print(text)
