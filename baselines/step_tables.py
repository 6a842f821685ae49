"""Tables of a reference's values on blocks of control steps, for batches that step in lockstep.

In a vector env every row shares the time ``k dt``, and evaluating a reference (``state``,
``control``: numpy on a tiny array) costs about as much for one time as for 64 of them. So the
experts and the safety net evaluate a block of the next steps at once and read the following steps
from it. A reference is evaluated element by element (:class:`chained_env.references.Reference`),
so a table's row has the bits of its time evaluated alone. :class:`StepTables` holds the guards,
written once for both users (:meth:`baselines.implicit.ImplicitFixedTimeExpert._period_at_step`,
:func:`baselines.safety._shared_features`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = ["StepTables"]


class StepTables:
    """The last ``keep`` tables of ``block`` steps, per (reference, key).

    :meth:`row` returns ``None`` (the caller evaluates the step alone, as it would without tables,
    and so warns or raises exactly as before) when:

    - the reference is not a frozen dataclass (its values could change between steps; the built-in
      references are frozen);
    - the block's evaluation raises, meets a floating-point event that numpy's current settings do
      not ignore (numpy's error state is per thread; Python's warning filters are not, so they are
      left as they are), is not finite somewhere or has another shape than expected;
    - with ``at``: the table's time at the step is not ``at`` (``==``).

    A block that could not be had is not tried again for the next ``block`` steps.

    ``tables`` entries are ``(reference, key, first step, times, table)``, newest first; ``failed[0]``
    is ``(reference, key, first step)`` of the last block that could not be had (or ``None``).
    Both are kept as the same list objects (modules alias them).
    """

    def __init__(self, block: int = 64, keep: int = 4):
        self.block, self.keep = int(block), int(keep)
        self.tables: list = []
        self.failed: list = [None]

    def row(self, reference: Any, key: Any, k: int, times: Callable[[int], np.ndarray],
            evaluate: Callable[[np.ndarray], np.ndarray], shape: tuple[int, ...],
            finish: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None, at: float | None = None):
        """The ``(1, ...)`` row at step ``k >= 0`` of the table of ``(reference, key)``, or ``None``.

        :param times: ``k0 -> the block's times (block,)`` from its first step ``k0``.
        :param evaluate: ``times -> values`` of ``shape``, checked (strict error state, finite).
        :param finish: ``(times, values) -> table`` (default: the values), made after the checks,
            under the caller's error state.
        :param at: the time observed at step ``k``: a row is served only where its table time equals it.
        """
        if not (dataclasses.is_dataclass(reference) and type(reference).__dataclass_params__.frozen):
            return None
        for ref, kk, k0, T, table in self.tables:
            if ref is reference and kk == key and k0 <= k < k0 + T.shape[0] and (at is None or T[k - k0] == at):
                return table[k - k0:k - k0 + 1]
        failed = self.failed[0]
        if failed is not None and failed[0] is reference and failed[1] == key and failed[2] <= k < failed[2] + self.block:
            return None
        T = times(k)
        strict = {kind: ("ignore" if how == "ignore" else "raise") for kind, how in np.geterr().items()}
        try:
            with np.errstate(**strict):
                values = evaluate(T)
            ok = (values.shape == tuple(shape) and bool(np.isfinite(values).all())
                  and (at is None or T[0] == at))
        except Exception:  # noqa: BLE001 - any failure of the user's reference: the step alone decides
            ok = False
        if not ok:
            self.failed[0] = (reference, key, k)
            return None
        table = values if finish is None else finish(T, values)
        self.tables[:] = [(reference, key, k, T, table)] + self.tables[:self.keep - 1]
        return table[:1]
