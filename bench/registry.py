"""One registry idea for tasks, encoders, conditions and methods.

An entry is an instance of a typed, frozen config dataclass, registered under its ``name``.  Entries are
discovered by importing every module of the entry package (so adding an entry is adding one file, with no
``__init__`` to edit); those modules import only light dependencies at import time and the heavy ones
(diffusers, transformers, simulators) inside ``build``.
"""
from __future__ import annotations

import dataclasses
import importlib
import importlib.util
import pkgutil
import sys
import traceback
from typing import Generic, Iterator, TypeVar

from bench.errors import UserError, unknown_name
from bench.io import first_line

T = TypeVar("T")


class RegistrationError(UserError):
    """An entry the registry refuses (a name another module took, a hook its class lacks): it names the module."""


class Registry(Generic[T]):
    def __init__(self, kind: str, package: str, cli_hint: str = ""):
        self.kind = kind
        self.package = package
        self.cli_hint = cli_hint
        self._entries: dict[str, T] = {}
        #: The module that registered each entry, for errors that must name the file.
        self._modules: dict[str, str] = {}
        self._unlisted: set[str] = set()
        self._discovered = False
        #: The plugin module being imported by discovery (a helper it calls may do the registering).
        self._importing = ""

    def register(self, entry: T, listed: bool = True) -> T:
        """Register a config instance under ``entry.name``; returns it so modules can keep a handle.

        An unlisted entry is found by name (``get``, ``in``) but is not among ``names()`` / iteration: a task
        composed of listed tasks (a multi-task run, suites/multitask.py) has no simulator of its own, so the
        listings that mean simulator tasks (demos, suite selections, the suite contract tests) skip it."""
        if not dataclasses.is_dataclass(entry) or isinstance(entry, type):
            raise TypeError(f"{self.kind} entries are dataclass instances, got {entry!r}")
        name = getattr(entry, "name")
        module = self._importing or sys._getframe(1).f_globals.get("__name__", "?")
        if name in self._entries and self._entries[name] != entry:
            first = self._modules.get(name, "?")
            where = f"by {first} and by {module}" if first != module else f"twice by {module}"
            raise RegistrationError(f"{self.kind} {name!r} is registered {where}, with different configs",
                                    f"give the new one another name ({self.cli_hint or 'the names taken'})")
        gaps = contract_gaps(entry)
        if gaps:  # found when the plugin is imported, not when a run reaches the hook
            raise RegistrationError(f"{self.kind} {name!r} ({type(entry).__name__} in {module}) defines no "
                                    f"{' or '.join(gaps)}", f"add {'them' if len(gaps) > 1 else 'it'} to the class "
                                    "(the base class's docstrings say what each returns; README: Extending)")
        self._entries[name] = entry
        self._modules.setdefault(name, module)
        if not listed:
            self._unlisted.add(name)
        return entry

    def _discover(self) -> None:
        if self._discovered:
            return
        self._discovered = True
        module = importlib.import_module(self.package)
        if hasattr(module, "__path__"):
            for info in sorted(pkgutil.iter_modules(module.__path__), key=lambda m: m.name):
                if not info.name.startswith("_"):
                    self._import_plugin(f"{self.package}.{info.name}")

    def _import_plugin(self, name: str) -> None:
        """A plugin file that fails to import is one error naming it and where it failed (a new file being
        written is the usual cause), not a traceback from inside the registry; discovery is retried next time."""
        self._importing = name
        try:
            importlib.import_module(name)
        except RegistrationError:  # the registry's own refusals (a name taken, a hook missing) name file and fix
            self._discovered = False
            raise
        except Exception as e:  # noqa: BLE001 - any error in user plugin code
            self._discovered = False
            line = _plugin_line(name, e)
            where = f" at {line}" if line else ""
            # A SyntaxError's text already ends with its "(file, line N)": the place is said once.
            what = e.msg if isinstance(e, SyntaxError) and e.msg else first_line(e)
            raise UserError(f"{self.kind} plugin {name} failed to import: {type(e).__name__}: {what}{where}",
                            f"fix that file, or rename it with a leading '_' to leave it out of `{self.kind}` "
                            "discovery") from e
        finally:
            self._importing = ""

    def get(self, name: str) -> T:
        self._discover()
        if name not in self._entries:
            raise unknown_name(self.kind, name, self._entries, self.cli_hint)
        return self._entries[name]

    def module_of(self, name: str) -> str:
        """The module that registered ``name`` (for errors about an entry's own settings)."""
        self._discover()
        return self._modules.get(name, "?")

    def names(self) -> list[str]:
        self._discover()
        return sorted(n for n in self._entries if n not in self._unlisted)

    def unlisted(self) -> list[str]:
        """The entries found by name but left out of ``names()`` (multi-task runs), for listings that show all."""
        self._discover()
        return sorted(self._unlisted)

    def __contains__(self, name: str) -> bool:
        self._discover()
        return name in self._entries

    def __iter__(self) -> Iterator[T]:
        return iter(self.get(n) for n in self.names())


def contract_gaps(entry) -> list[str]:
    """The hooks an entry's class leaves undefined: methods its base marks ``abc.abstractmethod`` (a condition's
    ``build``), plus what the entry's own ``contract_gaps()`` names (an encoder's either-or hooks).  The bases are
    plain dataclasses, not ABCs, so nothing else would stop an entry that lacks one until a run calls it."""
    cls = type(entry)
    gaps = [n for n in dir(cls) if getattr(getattr(cls, n, None), "__isabstractmethod__", False)]
    own = getattr(entry, "contract_gaps", None)
    return gaps + [g for g in (own() if callable(own) else []) if g not in gaps]


def _plugin_line(module: str, e: BaseException) -> str:
    """file:line in the plugin itself: a SyntaxError's own place, else the plugin's last frame in the traceback
    (an error raised inside a library it imports points back at the plugin's import line)."""
    if isinstance(e, SyntaxError) and e.filename:
        return f"{e.filename}:{e.lineno}"
    try:
        spec = importlib.util.find_spec(module)
    except Exception:  # noqa: BLE001 - the place is a courtesy: never a second error
        spec = None
    frames = traceback.extract_tb(e.__traceback__)
    own = [f for f in frames if spec is not None and f.filename == spec.origin]
    return f"{own[-1].filename}:{own[-1].lineno}" if own else ""


TASKS: Registry = Registry("task", "suites", "list them with `bench list tasks`")
ENCODERS: Registry = Registry("encoder", "encoders", "list them with `bench list encoders`")
CONDITIONS: Registry = Registry("condition", "conditions", "list them with `bench list conditions`")
METHODS: Registry = Registry("method", "bench.methods", "list them with `bench list methods`")
RECIPES: Registry = Registry("recipe", "pretraining.recipes", "list them with `bench pretrain --list`")
