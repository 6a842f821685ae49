"""What the command lines of train/ share: arguments from a dataclass, package versions, the command
as run, and the rewriting of marked blocks in the docs.

- :func:`parse_args`: a frozen dataclass is the CLI (CleanRL style): every field becomes
  ``--field-name`` (booleans ``--flag``/``--no-flag``, tuples ``--field a b``) and the docstring
  under the field is its help. Used by ``train.train``, ``train.compare``, ``train.export_expert``
  and ``train.plot_curves``.
- :func:`versions`: the package versions a run records (``config.json`` of a model, compare's
  ``results.json``).
- :func:`command_line`: the command as run, quoted for a shell.
- :func:`replace_between`: the text between ``<!-- tag:begin -->`` and ``<!-- tag:end -->`` of a
  file (README.md and docs/ blocks that commands regenerate).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import itertools
import platform
import shlex
import sys
import typing
from importlib import metadata
from pathlib import Path
from typing import Any

__all__ = ["command_line", "field_docs", "parse_args", "replace_between", "versions"]


def field_docs(cls) -> dict[str, str]:
    """``field -> docstring`` of a dataclass: the string literal under each annotated field."""
    body = ast.parse(inspect.getsource(cls)).body[0].body
    return {
        node.target.id: str(nxt.value.value)
        for node, nxt in itertools.pairwise(body)
        if isinstance(node, ast.AnnAssign) and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
    }


def _module_of(cls) -> tuple[str, str]:
    """``(module name as run with -m, its docstring)`` of the module defining ``cls``."""
    module = sys.modules.get(cls.__module__)
    name = cls.__module__
    if name == "__main__":
        spec = getattr(module, "__spec__", None)
        name = spec.name if spec is not None else Path(getattr(module, "__file__", "main")).stem
    return name, (getattr(module, "__doc__", None) or "")


def parse_args(argv: list[str] | None, cls: type, *, prog: str | None = None, description: str | None = None):
    """``cls`` (a dataclass) from the command line: ``--field-name value``, tuples as ``--field a b``
    (``tuple[T, ...]``: one or more, ``tuple[T, T]``: exactly two), booleans as ``--flag``/``--no-flag``.

    :param argv: the arguments (``None``: ``sys.argv[1:]``).
    :param cls: the dataclass; its field docstrings are the help, its defaults the defaults.
    :param prog: the program name in the usage line (default ``python -m <cls's module>``).
    :param description: the help's first line (default: the first line of ``cls``'s module docstring).
    """
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"`cls` must be a dataclass, got {cls!r}")
    module, doc = _module_of(cls)
    parser = argparse.ArgumentParser(
        prog=prog or f"python -m {module}",
        description=doc.split("\n")[0] if description is None else description,
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        kw: dict[str, Any] = {"default": f.default, "help": docs.get(f.name, "").replace("%", "%%"), "dest": f.name}
        ftype = hints[f.name]
        if ftype is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, **kw)
        elif typing.get_origin(ftype) is tuple:
            args = typing.get_args(ftype)
            nargs = "+" if args[-1] is Ellipsis else len(args)
            if args[0] is str:
                kw["metavar"] = "NAME"
            parser.add_argument(flag, type=args[0], nargs=nargs, **kw)
        else:
            parser.add_argument(flag, type=ftype, **kw)
    ns = vars(parser.parse_args(argv))
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in ns.items()})


def versions() -> dict[str, str]:
    """Versions of Python and of the packages a run depends on (from the installed metadata: no
    import of torch or SB3 needed); ``sb3_contrib`` only where it is installed."""
    import chained_env

    out = {"python": platform.python_version()}
    for key, dist in (("numpy", "numpy"), ("torch", "torch"), ("stable_baselines3", "stable-baselines3"),
                      ("gymnasium", "gymnasium"), ("chained_env", None), ("sb3_contrib", "sb3-contrib")):
        try:
            out[key] = chained_env.__version__ if dist is None else metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    return out


def command_line(argv: list[str] | None, prog: str) -> str:
    """``prog`` and the arguments (``None``: ``sys.argv[1:]``), quoted for a shell."""
    args = sys.argv[1:] if argv is None else argv
    return " ".join([prog, *(shlex.quote(a) for a in args)])


def replace_between(path: Path, tag: str, body: str) -> bool:
    """Replace the text between ``<!-- tag:begin -->`` and ``<!-- tag:end -->`` in ``path``; False if absent."""
    path = Path(path)
    if not path.is_file():
        return False
    text = path.read_text()
    begin, end = f"<!-- {tag}:begin -->", f"<!-- {tag}:end -->"
    if begin not in text or end not in text:
        return False
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    path.write_text(f"{head}{begin}\n{body}\n{end}{tail}")
    return True
