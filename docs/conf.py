"""Sphinx configuration of the sqpbmpc documentation.

Build (warnings are errors, as in ``tests/test_docs.py``)::

    python -m sphinx -W --keep-going -b html docs docs/_build/html
    python -m sphinx -W --keep-going -b doctest docs docs/_build/doctest

No network is needed: intersphinx is off, and MathJax is only loaded by the
browser that shows the pages.
"""

from __future__ import annotations

import sys
from pathlib import Path

import sqpbmpc

# The local extension that writes the API reference from ``__all__``.
sys.path.insert(0, str(Path(__file__).parent / "_ext"))

project = "sqpbmpc"
author = "sqpbmpc developers"
copyright = "sqpbmpc developers"
version = release = sqpbmpc.__version__

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.mathjax",
    "sphinx.ext.doctest",
    "numpydoc",
    "myst_parser",
    "public_api",
]

# Pages are reStructuredText or MyST markdown. The reports under results/ are
# written by the commands that produce them and included by the results pages
# (MyST's ``{include}``, which resolves a report's images relative to the
# report, or ``.. include::`` with the MyST parser for a report without
# images), never read as pages of their own.
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
exclude_patterns = ["_build", "results/**"]
templates_path: list[str] = []

# -- autodoc ----------------------------------------------------
autodoc_member_order = "bysource"
# Types are written in the NumPy-style docstrings; keep signatures short.
autodoc_typehints = "none"
# The reference is written by the ``public-api`` directive (docs/_ext), which
# also writes its summary tables; see there why sphinx.ext.autosummary is not used.

# -- numpydoc -----------------------------------------------------------------
# Members are documented by autodoc (``:members:``); numpydoc's own member
# tables would point at stub pages that do not exist.
numpydoc_show_class_members = False
numpydoc_class_members_toctree = False

# -- doctest ------------------------------------------------------------------
# The pages' examples are ``.. doctest::`` blocks, run by ``-b doctest``.
# Docstring examples run in their module's namespace (tests/test_docs.py), so
# the doctest builder leaves plain ``>>>`` blocks (docstrings) alone.
doctest_test_doctest_blocks = ""

# -- HTML -----------------------------------------------------------------------
html_theme = "pydata_sphinx_theme"
html_title = f"sqpbmpc {release}"
html_theme_options = {
    "navigation_with_keys": False,
    "show_toc_level": 2,
}
html_sidebars = {"**": []}
