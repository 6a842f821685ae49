"""rl-zoo3's entry points with the chained-env ids registered first.

    python -m train.zoo record_video --algo ppo --env ChainedTracking-v0 -f logs --exp-id 1 -n 200 -o videos
    python -m train.zoo enjoy --algo ppo --env ChainedTracking-v0 -f logs --exp-id 1 --no-render

``rl_zoo3.train`` and ``rl_zoo3.enjoy`` take ``--gym-packages chained_env``; ``rl_zoo3.record_video``
has no such option, so run on its own it cannot find ``ChainedTracking-v0``. This imports
:mod:`chained_env` (which registers the ids) and then runs the named rl-zoo3 module as ``__main__``
with the remaining arguments.
"""

from __future__ import annotations

import runpy
import sys

ENTRY_POINTS = ("train", "enjoy", "record_video", "record_training")


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] not in ENTRY_POINTS:
        raise SystemExit(f"usage: python -m train.zoo {{{','.join(ENTRY_POINTS)}}} [rl-zoo3 arguments]")
    import chained_env  # noqa: F401  (registers the env ids)

    sys.argv = [f"rl_zoo3.{argv[0]}", *argv[1:]]
    runpy.run_module(f"rl_zoo3.{argv[0]}", run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main()
