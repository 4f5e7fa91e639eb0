"""Generate the API reference from the packages' ``__all__`` at build time.

The directive::

    .. public-api:: sqpbmpc
       :order: problem layout simulate adjoint

documents a package from what it declares public, so a name added to
``__all__`` (or a new module) appears in the reference without editing any
``.rst`` file:

- the package docstring and a summary table of every name in
  ``package.__all__``;
- one section per public submodule (found by walking the package; modules and
  packages whose name starts with ``_`` are skipped), holding the module
  docstring and the module's public names: those in its ``__all__`` or, without
  ``__all__``, the classes and functions it defines. A name that the package
  re-exports is documented once, under its public path (``sqpbmpc.Behavior``)
  in the section of the module that defines it, with the defining path
  (``sqpbmpc.problem.Behavior``) registered as an alias so that references
  written inside that module resolve; every other name under the module's
  path (``sqpbmpc.derivatives.fd_jacobian``);
- a last section for package-level names that no submodule holds
  (``__version__``).

Classes, exceptions and functions go through autodoc (and numpydoc). Data
(constants, tables) is written as ``py:data`` with its ``#:`` comment and its
value: autodoc would show the docstring of the value's type (``str``,
``dict``) for data without a comment, and print long tables on one line.

``:exclude:`` names subpackages documented by a directive of their own (the
reference problems, installed as ``sqpbmpc.problems``), which are left out
whether or not the package walk finds them (it does in a regular install, not
in an editable one).

``:order:`` lists submodule names (relative to the package) that come first,
in that order; the others follow alphabetically. It changes the reading order
only, never what is documented. A submodule that fails to import, or an
``__all__`` entry that does not exist, is a Sphinx warning, so a build with
``-W`` fails on it.
"""

from __future__ import annotations

import importlib
import inspect
import pkgutil
import pprint
from dataclasses import dataclass
from types import ModuleType

from docutils.parsers.rst import directives
from sphinx.errors import PycodeError
from sphinx.pycode import ModuleAnalyzer
from sphinx.util import logging
from sphinx.util.docutils import SphinxDirective

logger = logging.getLogger(__name__)

#: Data whose ``repr`` is at most this long is shown in the signature line;
#: longer values are pretty-printed in a code block.
_INLINE_VALUE = 60
#: Longer values show at most this many lines.
_MAX_VALUE_LINES = 40


@dataclass(frozen=True)
class Entry:
    """One documented name: where it is shown, and where it comes from."""

    target: str  # the documented (public) path
    name: str  # the name in ``module``
    obj: object
    module: ModuleType | None  # the defining module (for data: the first to declare it)


def public_modules(package: ModuleType, order: list[str], exclude: tuple[str, ...] = ()) -> list[ModuleType]:
    """The package's public submodules but ``exclude`` and theirs, ``order`` first, the rest alphabetically."""
    found: dict[str, ModuleType] = {}

    def failed(name: str) -> None:
        logger.warning("public-api: cannot import %s", name, type="public_api")

    for info in pkgutil.walk_packages(package.__path__, package.__name__ + ".", onerror=failed):
        rel = info.name[len(package.__name__) + 1 :]
        if any(part.startswith("_") for part in rel.split(".")) or rel.split(".")[0] in exclude:
            continue
        try:
            found[rel] = importlib.import_module(info.name)
        except Exception as exc:  # report any import failure as a build warning
            logger.warning("public-api: cannot import %s: %s", info.name, exc, type="public_api")
    first = [found.pop(rel) for rel in order if rel in found]
    return first + [found[rel] for rel in sorted(found)]


def module_names(module: ModuleType) -> list[str]:
    """A module's public names: its ``__all__``, or the classes and functions it defines."""
    names = getattr(module, "__all__", None)
    if names is not None:
        return list(names)
    return [
        name
        for name, obj in vars(module).items()
        if not name.startswith("_") and _is_code(obj) and getattr(obj, "__module__", None) == module.__name__
    ]


def _is_code(obj: object) -> bool:
    return inspect.isclass(obj) or inspect.isroutine(obj)


def _home(name: str, obj: object, modules: list[ModuleType]) -> ModuleType | None:
    """The submodule that defines (or, for data, first declares) a package-level name."""
    if _is_code(obj):
        for mod in modules:
            if getattr(obj, "__module__", None) == mod.__name__:
                return mod
    for mod in modules:
        if name in module_names(mod) and getattr(mod, name, None) is obj:
            return mod
    return None


def _attr_doc(module: ModuleType | None, name: str) -> list[str]:
    """The ``#:`` comment (or string after the assignment) of a module-level name."""
    if module is None:
        return []
    try:
        docs = ModuleAnalyzer.for_module(module.__name__).find_attr_docs()
    except PycodeError:
        return []
    return list(docs.get(("", name), []))


def _doc(entry: Entry) -> list[str]:
    if _is_code(entry.obj):
        return (inspect.getdoc(entry.obj) or "").splitlines()
    return _attr_doc(entry.module, entry.name)


def _summary_text(entry: Entry) -> str:
    """The first paragraph of the entry's documentation, on one line."""
    return " ".join("\n".join(_doc(entry)).strip().split("\n\n")[0].split())


def _canonical(entry: Entry) -> str | None:
    """The defining path of an entry documented elsewhere (its alias), if any."""
    if inspect.isclass(entry.obj):
        return None  # autodoc registers classes under their canonical name itself
    if inspect.isroutine(entry.obj):
        path = f"{getattr(entry.obj, '__module__', '')}.{getattr(entry.obj, '__qualname__', '')}"
    elif entry.module is not None:
        path = f"{entry.module.__name__}.{entry.name}"
    else:
        return None
    return path if path != entry.target else None


def _entry_rst(entry: Entry) -> list[str]:
    obj = entry.obj
    if inspect.isclass(obj):
        if issubclass(obj, BaseException):
            return [f".. autoexception:: {entry.target}", "   :members:", "   :show-inheritance:", ""]
        return [f".. autoclass:: {entry.target}", "   :members:", ""]
    if inspect.isroutine(obj):
        return [f".. autofunction:: {entry.target}", ""]
    value = repr(obj)
    module, _, name = entry.target.rpartition(".")
    lines = [f".. py:data:: {name}", f"   :module: {module}"]
    if len(value) <= _INLINE_VALUE and "\n" not in value:
        lines.append(f"   :value: {value}")
    lines.append("")
    lines += [f"   {line}" if line else "" for line in _doc(entry)] + [""]
    if len(value) > _INLINE_VALUE or "\n" in value:
        shown = pprint.pformat(obj, width=88, sort_dicts=False).splitlines()
        if len(shown) > _MAX_VALUE_LINES:
            shown = shown[:_MAX_VALUE_LINES] + ["..."]
        lines += ["   .. code-block:: python", ""] + [f"      {line}" for line in shown] + [""]
    return lines


def _summary(entries: list[Entry]) -> list[str]:
    """A table of links and summaries, styled like an autosummary table.

    (``sphinx.ext.autosummary`` is not used: its first-sentence heuristic cuts
    summaries such as ``{x : x_1 <= ... <= x_n}`` inside the literal and then
    warns about the markup it broke.)
    """
    if not entries:
        return []
    lines = [".. list-table::", "   :class: autosummary longtable", "   :widths: 35 65", ""]
    for entry in entries:
        text = _summary_text(entry)
        lines += [f"   * - :py:obj:`~{entry.target}`", f"     - {text}" if text else "     -"]
    return lines + [""]


def _heading(text: str) -> list[str]:
    return [text, "-" * len(text), ""]


def package_rst(package: ModuleType, order: list[str], exclude: tuple[str, ...] = ()) -> tuple[list[str], list[Entry]]:
    """The reStructuredText that documents ``package``, and every entry in it."""
    pkg = package.__name__
    exported = []
    for name in getattr(package, "__all__", []):
        if hasattr(package, name):
            exported.append(name)
        else:
            logger.warning("public-api: %s.__all__ lists %r, which it does not define", pkg, name,
                           type="public_api")
    modules = public_modules(package, order, exclude)
    homes = {n: _home(n, getattr(package, n), modules) for n in exported}
    top = [Entry(f"{pkg}.{n}", n, getattr(package, n), homes[n]) for n in exported]

    lines = [f".. automodule:: {pkg}", "", *_heading(f"Names in ``{pkg}``")]
    lines += [f"Every name in ``{pkg}.__all__``:", ""] + _summary(top)
    every = list(top)

    seen = {id(e.obj): e.target for e in top if _is_code(e.obj)}  # classes and routines, documented once
    for mod in modules:
        entries = [e for e in top if e.module is mod]
        elsewhere: list[str] = []
        for name in module_names(mod):
            if not hasattr(mod, name):
                logger.warning("public-api: %s.__all__ lists %r, which it does not define", mod.__name__, name,
                               type="public_api")
                continue
            obj = getattr(mod, name)
            if name in exported and getattr(package, name) is obj:
                if homes[name] is not mod:
                    elsewhere.append(f"{pkg}.{name}")
            elif _is_code(obj) and id(obj) in seen:
                elsewhere.append(seen[id(obj)])
            else:
                entry = Entry(f"{mod.__name__}.{name}", name, obj, mod)
                entries.append(entry)
                every.append(entry)
                if _is_code(obj):
                    seen[id(obj)] = entry.target
        lines += _heading(f"``{mod.__name__}``")
        lines += [f".. automodule:: {mod.__name__}", ""] + _summary(entries)
        if elsewhere:
            refs = ", ".join(f":py:obj:`{t}`" for t in elsewhere)
            lines += [f"Also public here, documented elsewhere on this page: {refs}.", ""]
        for entry in entries:
            lines += _entry_rst(entry)

    rest = [e for e in top if e.module is None]
    if rest:
        lines += _heading(f"Other names in ``{pkg}``")
        for entry in rest:
            lines += _entry_rst(entry)
    return lines, every


class PublicAPI(SphinxDirective):
    """``.. public-api:: package`` with an optional ``:order:`` of submodules."""

    required_arguments = 1
    option_spec = {"order": directives.unchanged, "exclude": directives.unchanged}

    def run(self):
        name = self.arguments[0]
        try:
            package = importlib.import_module(name)
        except Exception as exc:  # any failure to import is a build warning
            logger.warning("public-api: cannot import %s: %s", name, exc, location=self.get_location(),
                           type="public_api")
            return []
        _pages(self.env).add(self.env.docname)
        lines, entries = package_rst(package, self.options.get("order", "").split(),
                                     tuple(self.options.get("exclude", "").split()))
        nodes = self.parse_text_to_nodes("\n".join(lines), allow_section_headings=True)
        py = self.env.get_domain("py")
        for entry in entries:
            alias = _canonical(entry)
            if alias and alias not in py.objects:
                kind = "function" if inspect.isroutine(entry.obj) else "data"
                py.note_object(alias, kind, entry.target, aliased=True, location=self.get_location())
        return nodes


def _pages(env) -> set[str]:
    """The documents that hold a ``public-api`` directive."""
    if not hasattr(env, "public_api_pages"):
        env.public_api_pages = set()
    return env.public_api_pages


def _always_outdated(app, env, added, changed, removed):
    # The content comes from the packages, not from the .rst source, so
    # incremental builds re-read these pages every time.
    return sorted(_pages(env) - set(removed))


def _purge(app, env, docname):
    _pages(env).discard(docname)


def _merge(app, env, docnames, other):
    _pages(env).update(_pages(other))


def setup(app):
    app.add_directive("public-api", PublicAPI)
    app.connect("env-get-outdated", _always_outdated)
    app.connect("env-purge-doc", _purge)
    app.connect("env-merge-info", _merge)
    return {"version": "1.0", "parallel_read_safe": True, "parallel_write_safe": True}
