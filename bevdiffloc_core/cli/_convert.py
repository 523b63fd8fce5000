"""What the converters (convert_kitti, convert_nclt, convert_oxford, robot_to_bag) share: the parser's
head (prog, description and epilog from the module docstring, the input and output positionals) and
tail (--no-progress, --storage, --overwrite), and the bag-writing step with its error handling
(``PROG: error: MESSAGE`` on stderr, exit status 2).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import Any

from bevdiffloc_core.bags import BagError
from bevdiffloc_core.datasets import DatasetError, write_bag

__all__ = ["converter_parser", "add_bag_options", "convert", "dropped_note"]


def converter_parser(prog: str, doc: str, source: str, source_help: str) -> argparse.ArgumentParser:
    """The parser with the tool's description and examples (``doc``: its module docstring, the first
    paragraph the description, the rest the epilog) and the positionals ``source`` and ``output``."""
    p = argparse.ArgumentParser(
        prog=prog,
        description=doc.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=doc.split("\n\n", 1)[1],
    )
    p.add_argument(source, help=source_help)
    p.add_argument("output", help="output bag folder (must not exist unless --overwrite)")
    return p


def add_bag_options(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The output bag's options, after the tool's own: --no-progress, --storage, --overwrite."""
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output bag")
    return p


def convert(
    prog: str,
    args: argparse.Namespace,
    open_source: Callable[[], Any],
    report: Callable[[Any, int], None],
    *,
    desc: Callable[[Any], str],
    map_info: Callable[[Any], dict] = lambda source: source.map_info,
    total: Callable[[Any], int | None] = len,
) -> int:
    """Open the tool's frame source, write it to ``args.output`` and print its summary; the exit status.

    ``open_source()`` builds the source (and may print notes about it); ``map_info``, ``total`` (the
    progress bar's length) and ``desc`` (its label) are read from the source; a source with a
    ``close`` method is closed after writing, on error too. A :class:`DatasetError`, :class:`BagError`
    or ``OSError`` from opening or writing is printed as ``PROG: error: MESSAGE`` on stderr and gives
    exit status 2 (nothing written); otherwise ``report(source, frames_written)`` prints the summary
    and the status is 0.
    """
    source = None
    try:
        source = open_source()
        n = write_bag(
            source,
            args.output,
            map_info=map_info(source),
            total=total(source),
            storage=args.storage,
            overwrite=args.overwrite,
            desc=desc(source),
            progress=not args.no_progress,
        )
    except (DatasetError, BagError, OSError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    finally:
        if callable(getattr(source, "close", None)):
            source.close()
    report(source, n)
    return 0


def dropped_note(dropped: dict[str, int]) -> str:
    """``dropped N`` and, when N > 0, the count of each reason: ``dropped 3 (no pose: 2, empty: 1)``."""
    n = sum(dropped.values())
    return f"dropped {n}" + (f" ({', '.join(f'{k}: {v}' for k, v in dropped.items())})" if n else "")
