"""``surgex sim …`` commands; the executive's CLI calls :func:`register_cli`."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def _preview(args: argparse.Namespace) -> int:
    from sim.preview import preview  # imported only when run: it loads MuJoCo

    for path in preview(args.seed, Path(args.out)):
        print(path)
    return 0


def register_cli(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``sim`` with its ``preview`` subcommand to an argparse subparsers object."""
    sim = subparsers.add_parser("sim", help="the MuJoCo digital twin")
    commands = sim.add_subparsers(dest="sim_command", required=True)
    preview = commands.add_parser("preview", help="render a seeded scene to PNG files")
    preview.add_argument("--seed", type=int, default=0)
    preview.add_argument("--out", type=Path, default=Path("sim-preview"))
    preview.set_defaults(func=_preview)
    return sim  # type: ignore[no-any-return]
