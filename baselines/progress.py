"""Progress of a long loop that suits a terminal, a file and a pipe alike.

:func:`progress` wraps an iterable: on a terminal (and with tqdm installed, the ``train`` extra) a
tqdm bar; otherwise plain lines, one every ~10% of the items (``desc: k/n units, t s (last:
label)``), never a carriage return, so a log file or a pipe gets readable lines. The same rule as
``train.report.Progress`` (the comparison's), for the modules of :mod:`baselines`, which cannot
import ``train``.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any, TextIO, TypeVar

__all__ = ["progress"]

T = TypeVar("T")


def _is_tty(stream: Any) -> bool:
    isatty = getattr(stream, "isatty", None)
    try:
        return bool(isatty is not None and isatty())
    except ValueError:  # (a closed stream)
        return False


def progress(items: Iterable[T], desc: str, unit: str = "item", *, total: int | None = None,
             label: Callable[[T], str] | None = None, stream: TextIO | None = None,
             enabled: bool = True) -> Iterator[T]:
    """Yield ``items``, reporting progress on ``stream`` (default ``sys.stderr``) after each.

    :param total: the number of items (default ``len(items)``; unknown: no percentages, a line every 10 items).
    :param label: the text shown for the item just finished (tqdm's postfix, the lines' ``last:``).
    :param enabled: ``False``: no output at all.
    """
    stream = sys.stderr if stream is None else stream
    if total is None:
        total = len(items) if hasattr(items, "__len__") else None  # type: ignore[arg-type]
    if not enabled:
        yield from items
        return
    bar = None
    if _is_tty(stream):
        try:
            from tqdm import tqdm
        except ImportError:
            tqdm = None
        if tqdm is not None:
            bar = tqdm(total=total, desc=desc, unit=unit, file=stream, dynamic_ncols=True)
    every = max(1, math.ceil(total / 10)) if total else 10
    t0 = time.perf_counter()
    n = 0
    try:
        for item in items:
            yield item
            n += 1
            text = label(item) if label is not None else ""
            if bar is not None:
                if text:
                    bar.set_postfix_str(text)
                bar.update()
            elif n % every == 0 or n == total:
                of = f"/{total}" if total else ""
                print(f"{desc}: {n}{of} {unit}s, {time.perf_counter() - t0:.0f} s" + (f" (last: {text})" if text else ""),
                      file=stream, flush=True)
    finally:
        if bar is not None:
            bar.close()
