"""The docstrings written under dataclass fields (PEP 257 attribute docstrings), read from source.

They are the manual of every config in the project: `qmlp train --help`, the sweep config's
help and the bridge's ROS parameter descriptions all come from them.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import textwrap


def field_docs(cls: type) -> dict[str, str]:
    """Docstrings written under each field of a dataclass (and its bases)."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if klass is object or not dataclasses.is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError):
            continue
        klass_def = tree.body[0]
        if not isinstance(klass_def, ast.ClassDef):
            continue
        body = klass_def.body
        for node, nxt in zip(body, body[1:], strict=False):
            if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
                continue  # not a field
            if isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str):
                docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs
