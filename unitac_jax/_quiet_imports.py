"""Quiet imports of optional backends.

mujoco.mjx prints "Failed to import warp" when its optional Warp backend (the `warp-lang` package) is not
installed. This package runs MJX's JAX backend, which does not need Warp, so those lines would only alarm a
user; `install()` drops them. The hook is an import finder that runs `mujoco.mjx.warp`'s own import with
stdout captured and passes every other line through, so it changes nothing else and imports nothing itself
(the runtime, which has no mujoco, is unaffected).
"""

from __future__ import annotations

import contextlib
import importlib.abc
import importlib.machinery
import io
import sys

_QUIET = "mujoco.mjx.warp"
_DROPPED = ("Failed to import warp", "Failed to import mujoco_warp")


class _Loader(importlib.abc.Loader):
    def __init__(self, inner):
        self.inner = inner

    def create_module(self, spec):
        return self.inner.create_module(spec)

    def exec_module(self, module):
        with contextlib.redirect_stdout(io.StringIO()) as out:
            self.inner.exec_module(module)
        for line in out.getvalue().splitlines():
            if not line.startswith(_DROPPED):
                print(line)


class _Finder(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name != _QUIET:
            return None
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        if spec is not None and spec.loader is not None:
            spec.loader = _Loader(spec.loader)
        return spec


def install() -> None:
    if not any(isinstance(f, _Finder) for f in sys.meta_path):
        sys.meta_path.insert(0, _Finder())
