"""Every error code the service can answer with is asserted by name in some test.

The codes are read from the source by parsing it (Python's ``ast``), not by matching
text: a ``code="..."`` keyword in any call in ``kb/`` or ``server/``, the default
``code`` of an error class wherever that class is raised without one, and the code
argument of ``server.errors.error_response``. A test *asserts a code by name* when the
code's string is compared (``==``, ``in``, ``!=``) in a test module, is an argument
of ``pytest.mark.parametrize`` there, or is passed to a helper of that module at a
parameter the helper compares. A new code without such an assertion fails
:func:`test_every_error_code_is_asserted_by_name`, which lists it with where it is raised.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

from tests.conftest import REPOSITORY

SOURCES = ("kb", "server")
THIS_FILE = Path(__file__).name


def _modules(folder: str) -> list[Path]:
    return sorted(path for path in (REPOSITORY / folder).rglob("*.py"))


def _string(node: ast.AST) -> str | None:
    return node.value if isinstance(node, ast.Constant) and isinstance(node.value, str) else None


def _called_name(call: ast.Call) -> str | None:
    if isinstance(call.func, ast.Name):
        return call.func.id
    if isinstance(call.func, ast.Attribute):
        return call.func.attr
    return None


def error_classes(trees: dict[Path, ast.Module]) -> dict[str, str]:
    """Name -> default code of every class that states a ``code = "..."`` of its own."""
    classes = {}
    for tree in trees.values():
        for node in ast.walk(tree):
            if isinstance(node, ast.ClassDef):
                for statement in node.body:
                    if (isinstance(statement, (ast.Assign, ast.AnnAssign))
                            and any(isinstance(t, ast.Name) and t.id == "code"
                                    for t in (statement.targets if isinstance(statement, ast.Assign)
                                              else [statement.target]))
                            and _string(statement.value) is not None):
                        classes[node.name] = _string(statement.value)
    return classes


def raised_codes() -> dict[str, list[str]]:
    """Code -> the places (``file:line``) in ``kb/`` and ``server/`` it can come from."""
    trees = {path: ast.parse(path.read_text(), str(path)) for folder in SOURCES for path in _modules(folder)}
    classes = error_classes(trees)
    found: dict[str, list[str]] = defaultdict(list)
    for path, tree in trees.items():
        where = path.relative_to(REPOSITORY)
        for node in ast.walk(tree):
            if not isinstance(node, ast.Call):
                continue
            name = _called_name(node)
            stated = [keyword for keyword in node.keywords if keyword.arg == "code"]
            for keyword in stated:
                if _string(keyword.value) is not None:
                    found[_string(keyword.value)].append(f"{where}:{node.lineno}")
            if name in classes and not stated:
                found[classes[name]].append(f"{where}:{node.lineno}")
            if name == "error_response" and len(node.args) >= 2 and _string(node.args[1]) is not None:
                found[_string(node.args[1])].append(f"{where}:{node.lineno}")
            if (name == "error_response" and len(node.args) >= 2 and isinstance(node.args[1], ast.Attribute)
                    and node.args[1].attr == "code" and isinstance(node.args[1].value, ast.Name)
                    and node.args[1].value.id in classes):
                found[classes[node.args[1].value.id]].append(f"{where}:{node.lineno}")
    return dict(found)


def _strings_in(node: ast.AST) -> set[str]:
    return {value for child in ast.walk(node) if (value := _string(child)) is not None}


def _checking_parameters(tree: ast.Module) -> dict[str, set[int | str]]:
    """Helper functions of a test module that compare some of their own parameters:
    name -> the positions and names of those parameters (``refused(response, 400, "code")``
    asserts the code it is given)."""
    helpers: dict[str, set[int | str]] = {}
    for function in ast.walk(tree):
        if not isinstance(function, ast.FunctionDef):
            continue
        names = [argument.arg for argument in function.args.args]
        compared = {child.id for node in ast.walk(function) if isinstance(node, ast.Compare)
                    for child in ast.walk(node) if isinstance(child, ast.Name)}
        checked = {index for index, name in enumerate(names) if name in compared}
        if checked:
            helpers[function.name] = checked | {names[index] for index in checked}
    return helpers


def asserted_codes() -> set[str]:
    """The strings compared, given to ``pytest.mark.parametrize``, or given to a helper at a
    parameter it compares, in the test modules."""
    named: set[str] = set()
    for path in _modules("tests"):
        if path.name == THIS_FILE:
            continue
        tree = ast.parse(path.read_text(), str(path))
        helpers = _checking_parameters(tree)
        for node in ast.walk(tree):
            if isinstance(node, ast.Compare) and any(
                    isinstance(op, (ast.Eq, ast.NotEq, ast.In, ast.NotIn)) for op in node.ops):
                named |= _strings_in(node)
            elif isinstance(node, ast.Call) and _called_name(node) == "parametrize":
                named |= _strings_in(node)
            elif isinstance(node, ast.Call) and _called_name(node) in helpers:
                checked = helpers[_called_name(node)]
                named |= {value for index, argument in enumerate(node.args)
                          if index in checked and (value := _string(argument)) is not None}
                named |= {value for keyword in node.keywords
                          if keyword.arg in checked and (value := _string(keyword.value)) is not None}
    return named


def test_the_scan_finds_the_codes_of_every_kind_of_source():
    codes = raised_codes()
    assert {"no_octomap", "bad_uid", "environment_exists"} <= set(codes)      # code="..." keywords
    assert {"payload_too_large", "bad_input", "not_found"} <= set(codes)     # class defaults, raised bare
    assert "internal_error" in codes                                         # server/errors.py
    assert any(place.startswith("kb/service/requests.py:") for place in codes["no_octomap"])


def test_every_error_code_is_asserted_by_name():
    codes = raised_codes()
    untested = sorted(set(codes) - asserted_codes())
    listing = "\n".join(f"  {code}: raised at {', '.join(codes[code][:3])}" for code in untested)
    assert not untested, (f"{len(untested)} of {len(codes)} error codes are never asserted by name in "
                          f"tests/ (compare the code, e.g. assert caught.value.code == \"...\"):\n{listing}")
