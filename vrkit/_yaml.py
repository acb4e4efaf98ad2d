"""YAML and JSON as vrkit reads them: ``yaml.safe_load`` / ``json.loads`` that refuse a key given
twice in one mapping.

PyYAML and ``json`` keep the last of two equal keys without a word, so a recipe that sets ``lr``
twice in one ``train:`` block silently trains with the second, and a splits file that names
``"train"`` twice silently drops the first list of scenes. vrkit refuses it instead, naming the key
path (and, for YAML, both lines).
"""

from __future__ import annotations

import json
import re
from typing import Any

import yaml

_MERGE = "tag:yaml.org,2002:merge"


class _Loader(yaml.SafeLoader):
    """SafeLoader that also reads ``1e-08`` and ``3E5`` as floats, as YAML 1.2 and JSON do.

    PyYAML follows YAML 1.1, whose floats need a dot: ``1e-08`` (what ``json.dumps`` writes for a
    small polynomial coefficient) would load as the string ``'1e-08'``."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


class DuplicateKeyError(ValueError):
    """A key given twice in one mapping: ``path`` (keys and list indices) and both 1-based lines
    (None for JSON, whose parser does not report positions)."""

    def __init__(self, path: tuple, first_line: int | None = None, second_line: int | None = None):
        self.path, self.first_line, self.second_line = path, first_line, second_line
        super().__init__(self.reason)

    @property
    def reason(self) -> str:
        if self.first_line is None:
            return "given twice in one JSON object; JSON would keep the last silently"
        return f"given twice in one mapping (lines {self.first_line} and {self.second_line}); YAML would keep the last silently"


def load_yaml(text: str) -> Any:
    """``yaml.safe_load(text)`` (floats as YAML 1.2 writes them too, see :class:`_Loader`); a key
    repeated within one mapping raises :class:`DuplicateKeyError`.

    Syntax errors are ``yaml.YAMLError`` as before. YAML's merge key (``<<: *defaults``) may still
    be overridden by the mapping's own keys: that is what it is for.
    """
    loader = _Loader(text)
    try:  # one parse: the node tree is checked, then built (what yaml.safe_load does in one step)
        node = loader.get_single_node()
        if node is None:
            return None
        _check(node, ())
        return loader.construct_document(node)
    finally:
        loader.dispose()


def _check(node: yaml.Node | None, path: tuple) -> None:
    if isinstance(node, yaml.MappingNode):
        seen: dict[tuple[str, str], yaml.Node] = {}
        for key_node, value_node in node.value:
            if key_node.tag == _MERGE or not isinstance(key_node, yaml.ScalarNode):
                continue
            key = (key_node.tag, key_node.value)
            if key in seen:
                raise DuplicateKeyError((*path, key_node.value), seen[key].start_mark.line + 1, key_node.start_mark.line + 1)
            seen[key] = key_node
            _check(value_node, (*path, key_node.value))
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            _check(item, (*path, i))


class _Pairs(list):
    """A JSON object as its ``(key, value)`` pairs, in order, before duplicates are looked for."""


def load_json(text: str) -> Any:
    """``json.loads(text)``; a key repeated within one object raises :class:`DuplicateKeyError`.

    Syntax errors are ``json.JSONDecodeError`` (a ``ValueError``) as before.
    """
    return _unique(json.loads(text, object_pairs_hook=_Pairs), ())


def _unique(value: Any, path: tuple) -> Any:
    # Objects are built outside the parser's hook, which sees one object and not where it lies.
    if isinstance(value, _Pairs):
        out: dict = {}
        for key, item in value:
            if key in out:
                raise DuplicateKeyError((*path, key))
            out[key] = _unique(item, (*path, key))
        return out
    if isinstance(value, list):
        return [_unique(item, (*path, i)) for i, item in enumerate(value)]
    return value
