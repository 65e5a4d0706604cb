"""Sphinx configuration of the sb3-damsgrad documentation (``sphinx-build -W -b html docs docs/_build/html``)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from docutils import nodes
from sphinx.addnodes import pending_xref
from sphinx.application import Sphinx
from sphinx.environment import BuildEnvironment

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sb3_damsgrad import __version__  # noqa: E402

project = "sb3-damsgrad"
author = "sb3-damsgrad developers"
copyright = "2026, sb3-damsgrad developers"
version = release = __version__

extensions = ["myst_parser", "sphinx.ext.autodoc", "sphinx.ext.mathjax", "sphinx.ext.viewcode"]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
exclude_patterns = [
    "_build",
    # the experiments' own reports and data: their pages under experiments/ show them
    "results/**",
]

# MyST: $...$ maths, ::: fences, heading anchors for [text](page.md#anchor) links
myst_enable_extensions = ["dollarmath", "colon_fence", "deflist"]
myst_heading_anchors = 3
# the generated benchmark tables start at "##" (they are written to be read on their own too)
suppress_warnings = ["myst.header"]

# autodoc: reST field lists (:param name:), signatures with their type hints, members in source order
autodoc_default_options = {"members": True, "member-order": "bysource", "show-inheritance": True}
autodoc_typehints = "signature"
# defaults as written in the source (a sentinel's repr such as <no params> is no Python a signature can hold)
autodoc_preserve_defaults = True
autoclass_content = "both"
# every reference must resolve: a broken one fails the build (-W); types of the libraries below are
# not documented here, and no inventory is fetched (the build needs no network)
nitpicky = True
#: libraries whose types the signatures name; they are not documented here
EXTERNAL = "torch numpy np stable_baselines3 sb3_contrib gymnasium gym optuna rl_zoo3 yaml".split()
#: the standard library's, and the bare names the type hints use
STANDARD = "collections typing typing_extensions pathlib types argparse abc enum os".split()
BARE = "Tensor Optimizer ParamsT BaseAlgorithm BaseCallback KVWriter Trial Path ModuleType NamedTuple Callable".split()
BARE += "Iterable Sequence Mapping Any Self".split()
nitpick_ignore_regex = [
    (r"py:.*", rf"({'|'.join(EXTERNAL + STANDARD)})(\..*)?"),
    (r"py:.*", rf"({'|'.join(BARE)})"),
    # the experiments' modules: their pages and --help document them, the API reference does not
    (r"py:mod", r"sb3_damsgrad\.experiments(\..*)?"),
    # gymnasium.Wrapper's own attribute, named in the wrappers' docstrings
    (r"py:attr", r"env"),
    # private base classes that show-inheritance names
    (r"py:class", r"sb3_damsgrad(\.\w+)*\._\w+"),
]

html_theme = "furo"
html_title = f"sb3-damsgrad {release}"
html_static_path: list[str] = []


def _resolve_short_names(app: Sphinx, env: BuildEnvironment, node: pending_xref, contnode: nodes.Element) -> Any:
    """Resolve a docstring's ``:class:`DAmsGrad``` to the one object of that name the reference documents,
    wherever it is documented (the docstrings name the public objects without their module)."""
    if node.get("refdomain") != "py":
        return None
    domain = env.get_domain("py")
    # the docstrings name public objects as sb3_damsgrad.X, the package's re-export
    target = node["reftarget"].removeprefix("sb3_damsgrad.")
    found = domain.find_obj(env, node.get("py:module"), node.get("py:class"), target, node["reftype"], 1)  # type: ignore[attr-defined]
    matches = [(name, entry) for name, entry in found if not entry.aliased]
    # a method or attribute named alone is the one of the same module (a base class's ``step``)
    module = node.get("py:module")
    if len(matches) > 1 and module:
        matches = [(name, entry) for name, entry in matches if name.startswith(module + ".")]
    if len(matches) != 1:
        return None
    name = matches[0][0]
    return domain.resolve_xref(env, node["refdoc"], app.builder, node["reftype"], name, node, contnode)


def setup(app: Sphinx) -> None:
    app.connect("missing-reference", _resolve_short_names)
