"""xacro files expanded to URDF by the ``xacro`` package (PyPI), confined for untrusted input.

:func:`expand_xacro` takes the top file's path, the packages ``$(find NAME)`` and
``package://NAME`` name (folder paths), ``name:=value`` arguments and limits, and returns
the expanded URDF's bytes. No ROS installation is needed.

What xacro lets a file do, and what is done about it here (xacro 2.1, ``xacro/__init__.py``
and ``xacro/substitution_args.py``):

- ``${...}`` is Python's ``eval`` over a table of symbols with ``__builtins__`` emptied and
  names starting ``__`` refused. That still hands out ``type``, ``vars``,
  ``xacro.load_yaml`` (opens any path) and string methods that allocate gigabytes
  (``'x'.ljust(10**10)``), and ``9**9**9`` runs for ever. Here every expression is parsed
  first and only a small grammar passes (no lambda, no attribute or name starting ``_``,
  attributes only of xacro's namespaces, YAML data and a few pure string and list methods);
  ``*``, ``**``, ``<<``, ``+``, ``range``, ``sum``, ``str`` and ``repr`` are checked so that
  no value passes :data:`MAX_VALUE_LENGTH` items or :data:`MAX_INTEGER_BITS` bits, and
  string formatting with ``%`` or an f-string width is refused; ``vars``, ``type`` and the
  combinatorial ``math`` functions are gone; ``load_yaml`` reads only confined files.
- ``$(eval ...)`` is a plain ``eval`` with the builtins (``open`` among them): here it
  goes through the same checked grammar. ``$(env X)`` and ``$(optenv X)`` read the server's
  environment: ``env`` is refused, ``optenv`` gives its default. ``$(find PKG)`` names only
  the packages given.
- ``<xacro:include filename=...>`` opens any path, globs included: when ``confine`` is
  given, every file read (includes, YAML) must lie inside one of its folders, after
  symbolic links are resolved; a document may not declare a DTD (no entity expansion).
- Macros may call each other without end: the calls are counted (:data:`MAX_MACRO_CALLS`)
  and so are the elements they copy (:data:`MAX_EXPANDED_ELEMENTS`); the expanded
  document is refused beyond ``max_bytes``.

What is not bounded here is time within one expression of the allowed grammar (a
comprehension over ``range(100000)`` nested in another): that is for the killable worker
process uploads are parsed in. xacro keeps its state in module globals, so expansions are
serialised by a lock; each takes milliseconds.
"""

from __future__ import annotations

import ast
import glob
import math
import os
import threading
from collections.abc import Iterable, Mapping
from contextlib import contextmanager
from pathlib import Path

from kb.errors import BadInput

#: Longest string, list or tuple an expression may make.
MAX_VALUE_LENGTH = 1_000_000
#: Largest integer an expression may make, in bits.
MAX_INTEGER_BITS = 4096
#: Most macro calls in one expansion (the PR2's xacro makes a few hundred; xacro takes ~0.2 ms a call).
MAX_MACRO_CALLS = 5_000
#: Most elements macro calls may copy in one expansion.
MAX_EXPANDED_ELEMENTS = 500_000
#: Most files (includes and YAML) one expansion may read.
MAX_INCLUDED_FILES = 1000
#: Largest file an expansion reads, bytes.
MAX_FILE_BYTES = 16 * 1024 * 1024

_LOCK = threading.Lock()
_ALLOWED_NODES = (
    ast.Expression, ast.Constant, ast.Name, ast.Load, ast.BinOp, ast.UnaryOp, ast.BoolOp,
    ast.Compare, ast.IfExp, ast.Call, ast.keyword, ast.Attribute, ast.Subscript, ast.Slice,
    ast.Tuple, ast.List, ast.Dict, ast.Set, ast.ListComp, ast.GeneratorExp, ast.SetComp,
    ast.DictComp, ast.comprehension, ast.Store, ast.JoinedStr, ast.FormattedValue,
    ast.operator, ast.unaryop, ast.boolop, ast.cmpop, ast.expr_context,
)
#: Methods of strings, lists and dicts an expression may call: none makes a value much
#: larger than its inputs.
_SAFE_METHODS = frozenset({
    "lower", "upper", "strip", "lstrip", "rstrip", "split", "rsplit", "startswith", "endswith",
    "find", "rfind", "index", "count", "isdigit", "isalpha", "isalnum", "title", "capitalize",
    "keys", "values", "items", "get", "real", "imag",
})
_DROPPED_SYMBOLS = ("vars", "type", "factorial", "comb", "perm", "prod", "load_yaml",
                    "abs_filename", "message", "warning", "error", "print_location")


class XacroRefused(BadInput):
    """A xacro expansion refused: what the file asked for and why it may not."""

    def __init__(self, message: str, *, code: str = "bad_xacro") -> None:
        super().__init__(message, code=code)


def is_xacro(filename: str | None) -> bool:
    """Whether a description is a xacro file: by its name, ``*.xacro``, as ROS names them.

    Not by the content: URDFs such as TurtleBot3's ROS 2 ones declare the xacro namespace
    for a ``${namespace}`` their launch files replace, and are read as they are.
    """
    return bool(filename and filename.lower().endswith(".xacro"))


def parse_xacro_arguments(items: Iterable[str]) -> dict[str, str]:
    """``name:=value`` (or ``name=value``) items as a dict; blank items (an empty form field) are skipped.

    Raises
    ------
    BadInput
        An item without a name or a ``:=``.
    """
    arguments = {}
    for item in items:
        if not str(item).strip():
            continue
        name, separator, value = str(item).partition(":=")
        if not separator:
            name, separator, value = str(item).partition("=")
        if not separator or not name.strip():
            raise BadInput(f"a xacro argument is name:=value, not {item!r}", code="bad_xacro_argument")
        arguments[name.strip()] = value
    return arguments


def expand_xacro(top: Path, *, packages: Mapping[str, Path] | None = None,
                 arguments: Mapping[str, str] | None = None, confine: Iterable[Path] | None = None,
                 max_bytes: int = 64 * 1024 * 1024) -> bytes:
    """Expand the xacro file ``top`` into URDF bytes.

    Parameters
    ----------
    packages:
        Package name -> its folder, for ``$(find NAME)``.
    arguments:
        ``name:=value`` arguments (``xacro:arg`` defaults apply to the others).
    confine:
        Folders every file read must lie in (an upload's extracted tree); ``None`` on the
        command line, where the user's own files are read as xacro would.
    max_bytes:
        Largest expanded document.

    Raises
    ------
    BadInput
        ``bad_xacro``: xacro refused the file (the message is xacro's, with the file and
        macro); ``xacro_refused``: an expression, substitution or include this service does
        not allow for uploads; ``xacro_include_missing``: an include or package that cannot
        be resolved (the message says how to provide it); ``xacro_too_large``: a limit passed.
    """
    import xacro

    state = _Expansion(Path(top), dict(packages or {}),
                       [Path(folder).resolve() for folder in confine] if confine is not None else None)
    state.check_file(Path(top))
    with _LOCK, _patched(xacro, state):
        try:
            document = xacro.process_file(str(top), mappings={str(k): str(v) for k, v in (arguments or {}).items()})
            text = document.toxml(encoding="utf-8")
        except BadInput:
            raise
        except xacro.XacroException as error:
            cause = error.exc
            while isinstance(cause, xacro.XacroException):
                cause = cause.exc
            if isinstance(cause, BadInput):
                raise cause from None
            raise XacroRefused(f"xacro could not expand {top.name}: {_one_line(error)}") from None
        except RecursionError:
            raise XacroRefused(f"xacro could not expand {top.name}: macros or properties refer to "
                               "themselves without end", code="xacro_too_large") from None
        except Exception as error:  # noqa: BLE001 - xacro raises anything from XML to KeyError
            raise XacroRefused(f"xacro could not expand {top.name}: {type(error).__name__}: "
                               f"{_one_line(error)}") from None
        finally:
            xacro.substitution_args_context["arg"] = {}
    if len(text) > max_bytes:
        raise XacroRefused(f"the expanded URDF has {len(text)} bytes; the limit is {max_bytes}",
                           code="xacro_too_large")
    return text


def _one_line(error: Exception) -> str:
    return " ".join(str(error).split())[:500]


class _Expansion:
    """What one expansion may read, and what it has used."""

    def __init__(self, top: Path, packages: dict[str, Path], confine: list[Path] | None) -> None:
        self.top = top
        self.packages = packages
        self.confine = confine
        self.files = 0
        self.macro_calls = 0
        self.elements = 0

    def check_file(self, path: Path) -> Path:
        """``path`` resolved, if an expansion may read it (inside ``confine``, a regular file)."""
        resolved = Path(path).resolve()
        if self.confine is not None and not any(resolved.is_relative_to(root) for root in self.confine):
            raise XacroRefused(f"the xacro reads {path}, which is outside the uploaded package(s); "
                               "only files of the ZIP may be included", code="xacro_refused")
        self.files += 1
        if self.files > MAX_INCLUDED_FILES:
            raise XacroRefused(f"the xacro reads more than {MAX_INCLUDED_FILES} files",
                               code="xacro_too_large")
        return resolved

    def find(self, package: str) -> str:
        if package in self.packages:
            return str(Path(self.packages[package]).resolve())
        known = ", ".join(sorted(self.packages)) or "none"
        raise XacroRefused(f"the xacro needs package {package!r} ($(find {package})), which is not given "
                           f"(packages given: {known}); put the package's folder, with its package.xml, "
                           f"in the ZIP, or give --package-path {package}=DIR",
                           code="xacro_include_missing")


# -- expressions --------------------------------------------------------------------------

def _check_expression(text: str) -> ast.Expression:
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as error:
        raise XacroRefused(f"the xacro expression {text!r} is not valid: {error.msg}") from None
    for node in ast.walk(tree):
        if not isinstance(node, _ALLOWED_NODES):
            raise XacroRefused(f"the xacro expression {text!r} uses {type(node).__name__}, which "
                               "uploads may not", code="xacro_refused")
        name = getattr(node, "id", None) or getattr(node, "attr", None) or getattr(node, "arg", None)
        if isinstance(name, str) and name.startswith("_"):
            raise XacroRefused(f"the xacro expression {text!r} uses the name {name!r}; names starting "
                               "with '_' are not allowed", code="xacro_refused")
        if isinstance(node, ast.FormattedValue) and node.format_spec is not None:
            raise XacroRefused(f"the xacro expression {text!r} uses an f-string format spec, which uploads "
                               "may not (a width allocates its size)", code="xacro_refused")
        if isinstance(node, (ast.ListComp, ast.GeneratorExp, ast.SetComp, ast.DictComp)):
            if len(node.generators) > 1 or any(
                    isinstance(inner, (ast.ListComp, ast.GeneratorExp, ast.SetComp, ast.DictComp))
                    for generator in node.generators for inner in ast.walk(generator.iter)):
                raise XacroRefused(f"the xacro expression {text!r} nests comprehensions",
                                   code="xacro_refused")
    return ast.fix_missing_locations(_Guarded().visit(tree))


class _Guarded(ast.NodeTransformer):
    """Routes the operators that can make huge values, and attribute access, through checks."""

    _OPERATORS = {ast.Mult: "_re_mul", ast.Pow: "_re_pow", ast.LShift: "_re_lshift", ast.Add: "_re_add",
                  ast.Mod: "_re_mod"}

    def visit_BinOp(self, node: ast.BinOp) -> ast.AST:
        self.generic_visit(node)
        guard = self._OPERATORS.get(type(node.op))
        if guard is None:
            return node
        return ast.copy_location(ast.Call(ast.Name(guard, ast.Load()), [node.left, node.right], []), node)

    def visit_Attribute(self, node: ast.Attribute) -> ast.AST:
        self.generic_visit(node)
        return ast.copy_location(ast.Call(ast.Name("_re_attribute", ast.Load()),
                                          [node.value, ast.Constant(node.attr)], []), node)


def _sized(value):
    if isinstance(value, (str, bytes, list, tuple)) and len(value) > MAX_VALUE_LENGTH:
        raise XacroRefused(f"a xacro expression makes a value of {len(value)} items; the limit is "
                           f"{MAX_VALUE_LENGTH}", code="xacro_too_large")
    if isinstance(value, int) and value.bit_length() > MAX_INTEGER_BITS:
        raise XacroRefused(f"a xacro expression makes an integer of more than {MAX_INTEGER_BITS} bits",
                           code="xacro_too_large")
    return value


def _length(value) -> int:
    return len(value) if isinstance(value, (str, bytes, list, tuple)) else 1


def _re_mul(left, right):
    sequences = (str, bytes, list, tuple)
    if isinstance(left, int) and not isinstance(left, bool) and isinstance(right, sequences):
        left, right = right, left
    if isinstance(right, int) and not isinstance(right, bool) and isinstance(left, sequences):
        if len(left) * max(right, 0) > MAX_VALUE_LENGTH:
            _too_long(len(left) * right)
    elif isinstance(left, int) and isinstance(right, int):
        if left.bit_length() + right.bit_length() > MAX_INTEGER_BITS + 1:
            _too_many_bits()
    return _sized(left * right)


def _re_pow(base, exponent):
    if isinstance(base, int) and isinstance(exponent, int) and exponent > 0 and abs(base) > 1:
        if exponent * math.log2(abs(base)) > MAX_INTEGER_BITS:
            _too_many_bits()
    return _sized(base ** exponent)


def _re_lshift(value, shift):
    if isinstance(value, int) and isinstance(shift, int) and value.bit_length() + shift > MAX_INTEGER_BITS:
        _too_many_bits()
    return _sized(value << shift)


def _re_add(left, right):
    if _length(left) + _length(right) > MAX_VALUE_LENGTH:
        _too_long(_length(left) + _length(right))
    return _sized(left + right)


def _re_mod(left, right):
    if isinstance(left, (str, bytes)):
        raise XacroRefused("a xacro expression formats a string with '%', which uploads may not "
                           "(a width allocates its size)", code="xacro_refused")
    return left % right


def _re_sum(values, start=0):
    if not isinstance(start, (int, float, complex)):
        raise XacroRefused("a xacro expression sums sequences, which uploads may not", code="xacro_refused")
    return _sized(sum(values, start))


def _text_size(value, budget: int = MAX_VALUE_LENGTH) -> int:
    """An upper estimate of ``str(value)``'s length, stopping once past ``budget``."""
    if isinstance(value, (str, bytes)):
        return len(value) + 2
    if isinstance(value, dict):
        value = [item for pair in value.items() for item in pair]
    if isinstance(value, (list, tuple, set, frozenset, range)):
        total = 2
        for item in value:
            total += _text_size(item, budget - total) + 2
            if total > budget:
                break
        return total
    return 64  # numbers: Python refuses ints of more than 4300 digits as text anyway


def _text_guard(convert):
    def checked(value=""):
        if _text_size(value) > MAX_VALUE_LENGTH:
            _too_long(_text_size(value))
        return convert(value)
    return checked


def _too_long(length: int):
    raise XacroRefused(f"a xacro expression makes a value of {length} items; the limit is "
                       f"{MAX_VALUE_LENGTH}", code="xacro_too_large")


def _too_many_bits():
    raise XacroRefused(f"a xacro expression makes an integer of more than {MAX_INTEGER_BITS} bits",
                       code="xacro_too_large")


def _re_range(*arguments):
    values = range(*arguments)
    if len(values) > MAX_VALUE_LENGTH:
        _too_long(len(values))
    return values


def _attribute_guard(namespaces: tuple[type, ...]):
    def _re_attribute(value, name: str):
        if isinstance(value, namespaces) or name in _SAFE_METHODS:
            return getattr(value, name)
        raise XacroRefused(f"a xacro expression reads .{name} of a {type(value).__name__}, which "
                           "uploads may not", code="xacro_refused")
    return _re_attribute


# -- patching xacro for one expansion -------------------------------------------------------

@contextmanager
def _patched(xacro, state: _Expansion):
    """Replace, for one expansion, the parts of xacro that read files, the environment or
    evaluate Python, by confined and checked ones."""
    from defusedxml import minidom as safe_minidom

    original = {name: getattr(xacro, name) for name in (
        "safe_eval", "eval_extension", "get_include_files", "parse", "handle_macro_call",
        "is_valid_name", "_global_symbols")}
    guards = {"_re_mul": _re_mul, "_re_pow": _re_pow, "_re_lshift": _re_lshift, "_re_add": _re_add,
              "_re_mod": _re_mod,
              "_re_attribute": _attribute_guard((xacro.NameSpace, xacro.YamlDictWrapper, xacro.YamlListWrapper))}

    def safe_eval(expression, symbols, local_symbols=None):
        code = compile(_check_expression(str(expression)), "<expression>", "eval")
        symbols.update(__builtins__=guards)
        value = _sized(eval(code, symbols, local_symbols))  # noqa: S307 - the checked grammar above
        if isinstance(value, (list, tuple, set, frozenset, dict)) and _text_size(value) > MAX_VALUE_LENGTH:
            _too_long(_text_size(value))  # xacro writes the value out as text
        return value

    def load_yaml(filename):
        path = state.check_file(Path(xacro.abs_filename_spec(str(filename))))
        if path.stat().st_size > MAX_FILE_BYTES:
            raise XacroRefused(f"{filename} is larger than {MAX_FILE_BYTES} bytes", code="xacro_too_large")
        # Not xacro's load_yaml: that one adds its unit tags (!degrees ...) to yaml.SafeLoader
        # itself, with xacro's own eval behind them, for every later safe_load of the process.
        return xacro.YamlListWrapper.wrap(yaml.load(path.read_text(encoding="utf-8"), Loader=loader))

    def eval_extension(text: str):
        inner = text[2:-1].strip()
        command, _, rest = inner.partition(" ")
        if command == "eval":
            symbols = {name: xacro.substitution_args_context["arg"].get(name)
                       for name in xacro.substitution_args_context.get("arg", {})}
            table = xacro.Table(symbols_table)
            table.update({"arg": lambda name: xacro.substitution_args_context["arg"][name],
                          "dirname": lambda: os.path.dirname(xacro.filestack[-1] or ""),
                          "find": state.find, "optenv": lambda name, default="": default})
            for name, value in symbols.items():
                table._setitem(name, value, unevaluated=False)
            return str(safe_eval(rest, table))
        words = rest.split()
        if command == "find" and len(words) == 1:
            return state.find(words[0])
        if command == "arg" and len(words) == 1:
            arguments = xacro.substitution_args_context.get("arg", {})
            if words[0] not in arguments:
                raise XacroRefused(f"the xacro needs argument {words[0]!r} ($(arg {words[0]})), which is "
                                   f"not given: pass {words[0]}:=VALUE")
            return arguments[words[0]]
        if command == "optenv" and words:
            return " ".join(words[1:])  # never the server's environment: the default
        if command == "env":
            raise XacroRefused(f"the xacro reads environment variable $({inner}); the service's "
                               "environment is not given to uploads: use a xacro argument instead",
                               code="xacro_refused")
        if command == "dirname" and not words:
            return os.path.dirname(xacro.filestack[-1] or "")
        raise XacroRefused(f"the xacro uses the substitution $({inner}); the service resolves $(find "
                           "PKG), $(arg NAME), $(optenv NAME DEFAULT), $(dirname) and $(eval EXPR)",
                           code="xacro_refused")

    def get_include_files(filename_spec, symbols):
        spec = xacro.abs_filename_spec(str(xacro.eval_text(filename_spec, symbols)))
        names = sorted(glob.glob(spec)) if any(c in spec for c in "*[?") else [spec]
        for name in names:
            path = Path(name)
            if not path.is_file():
                where = next((f" (package {package!r} is {folder})" for package, folder in state.packages.items()
                              if Path(name).resolve().is_relative_to(Path(folder).resolve())), "")
                raise xacro.XacroException(
                    f"the xacro includes {filename_spec!r}, which names {name}: no such file{where}; "
                    "add it to the package, or give the package that holds it (--package-path NAME=DIR, "
                    "or its folder with package.xml in the ZIP)", exc=FileNotFoundError(name))
            state.check_file(path)
            yield name

    def parse(source, filename=None):
        if source is None:
            path = Path(os.path.join(xacro.root_dir, filename))
            try:
                if path.stat().st_size > MAX_FILE_BYTES:
                    raise XacroRefused(f"{filename} is larger than {MAX_FILE_BYTES} bytes", code="xacro_too_large")
                source = path.read_text(encoding="utf-8")
            except (OSError, UnicodeDecodeError) as error:
                xacro.filestack.pop()
                raise xacro.XacroException(f"cannot read {filename}: {error}", exc=error) from None
        if isinstance(source, str):
            try:
                return safe_minidom.parseString(source, forbid_dtd=True)
            except Exception as error:  # noqa: BLE001 - expat and defusedxml errors alike
                raise XacroRefused(f"{filename or 'the xacro'} is not well-formed XML without a DTD: "
                                   f"{_one_line(error)}") from None
        return original["parse"](source, filename)

    def handle_macro_call(node, macros, symbols):
        if node.tagName.startswith("xacro:") and node.tagName != "xacro:call":
            state.macro_calls += 1
            if state.macro_calls > MAX_MACRO_CALLS:
                raise XacroRefused(f"the xacro makes more than {MAX_MACRO_CALLS} macro calls",
                                   code="xacro_too_large")
            try:
                body = xacro.resolve_macro(node.tagName[6:], macros, symbols)[2].body
            except (KeyError, AttributeError, TypeError):
                body = None
            if body is not None:
                state.elements += len(body.getElementsByTagName("*")) + 1
                if state.elements > MAX_EXPANDED_ELEMENTS:
                    raise XacroRefused(f"the xacro's macros copy more than {MAX_EXPANDED_ELEMENTS} "
                                       "elements", code="xacro_too_large")
        return original["handle_macro_call"](node, macros, symbols)

    def is_valid_name(name):
        return original["is_valid_name"](name) and not str(name).startswith("_")

    import yaml

    class loader(yaml.SafeLoader):  # noqa: N801 - a class made for this expansion
        pass

    for unit in xacro.ConstructUnits:
        def construct(yaml_loader, node, factor=unit.value.conversion_constant):
            return float(safe_eval(yaml_loader.construct_scalar(node), xacro.Table(symbols_table))) * factor
        loader.add_constructor(unit.value.tag, construct)
    symbols_table = _restricted_symbols(xacro, load_yaml)
    replacements = {"safe_eval": safe_eval, "eval_extension": eval_extension,
                    "get_include_files": get_include_files, "parse": parse,
                    "handle_macro_call": handle_macro_call, "is_valid_name": is_valid_name,
                    "_global_symbols": symbols_table}
    for name, value in replacements.items():
        setattr(xacro, name, value)
    try:
        yield
    finally:
        for name, value in original.items():
            setattr(xacro, name, value)
        xacro.all_includes = []  # xacro's list of every file it read, which would only grow


def _restricted_symbols(xacro, load_yaml) -> dict:
    """xacro's global symbols less those that reach out of the expression, plus a checked range."""
    symbols = xacro.create_global_symbols()
    for table in [symbols] + [value for value in symbols.values() if isinstance(value, xacro.NameSpace)]:
        for name in _DROPPED_SYMBOLS:
            dict.pop(table, name, None)
        if "range" in table:
            dict.__setitem__(table, "range", _re_range)
        # str() and repr() of a container of shared long strings would write each copy out.
        for name, guarded in (("sum", _re_sum), ("str", _text_guard(str)), ("repr", _text_guard(repr))):
            if name in table:
                dict.__setitem__(table, name, guarded)
    dict.__setitem__(symbols["xacro"], "load_yaml", load_yaml)
    return symbols
