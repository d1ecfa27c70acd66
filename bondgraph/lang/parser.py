"""Parser of the ``.bg`` language: source text in, :class:`ast.Module` out.

Stage: ``SourceFile -> ast.Module``.  The grammar lives in
``bondgraph/grammar/bg.lark``; the lark parse tree is turned into frozen
dataclass nodes (:mod:`bondgraph.lang.ast`) right away.  Unit literals are
converted to SI here.

Errors: every problem is a :class:`~bondgraph.errors.BgSyntaxError`.  Messages
come from :data:`TYPICAL_MISTAKES`, a table of typical mistakes (missing ``}``,
``=>`` for ``->``, a missing ``=``, ...); after an error the parser blanks the
offending line and tries again, so one run reports several errors.
"""
from __future__ import annotations

import os
import re
import sys
import threading
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Callable

from lark import Lark, Token, Transformer, Tree, v_args
from lark.exceptions import (LarkError, UnexpectedCharacters, UnexpectedEOF,
                             UnexpectedInput, UnexpectedToken, VisitError)

from ..errors import BgSyntaxError, Diagnostic, SourceSpan
from . import ast
from .units import UnitError, parse_unit

__all__ = ["parse", "grammar_text", "TYPICAL_MISTAKES", "RESERVED"]

GRAMMAR_PATH = Path(__file__).resolve().parent.parent / "grammar" / "bg.lark"

#: words that cannot be used as names
RESERVED = {"import", "data", "component", "model", "param", "input", "let", "port",
            "integrate", "signal", "output", "for", "in", "init", "fixed"}

MAX_ERRORS = 20

# Limits of the language (docs/language.md, "Limits").  Each is reported as a
# located syntax error, never as an internal error.
#: deepest nesting of the parse tree: each operator of a chain such as
#: ``a + b + c`` or ``a^b^c``, each unary sign, call, index and block is a level
MAX_NESTING = 200
#: longest number literal (characters): 1e308, the largest double, has 309 digits
MAX_NUMBER_CHARS = 400
#: longest string literal (doc strings, import and data paths), in characters
MAX_STRING_CHARS = 10000


def grammar_text() -> str:
    """The text of the grammar file ``bg.lark``."""
    return GRAMMAR_PATH.read_text(encoding="utf-8")


class _Postlex:
    """Drop newlines inside ``(...)`` and ``[...]`` and merge runs of newlines."""

    always_accept = ("_NL",)

    def process(self, stream):
        depth = 0
        prev_nl = True
        for tok in stream:
            if tok.type in ("LPAR", "LSQB"):
                depth += 1
            elif tok.type in ("RPAR", "RSQB"):
                depth = max(0, depth - 1)
            if tok.type == "_NL":
                if depth or prev_nl:
                    continue
                prev_nl = True
            else:
                prev_nl = False
            yield tok


_LARK_OPTIONS = dict(parser="lalr", lexer="contextual", propagate_positions=True,
                     maybe_placeholders=False, start="start")


def parser_cache_dir() -> Path | None:
    """The folder of the cached LALR tables, or None when caching is off or not private.

    The one cache folder of :mod:`bondgraph.cache`: ``BONDGRAPH_CACHE_DIR``
    (an empty value turns the cache off), else ``$XDG_CACHE_HOME/bondgraph``
    or ``~/.cache/bondgraph``; created 0700, and used only if it is owned by
    the user and nobody else can write to it.  The tables are a pickle, so a
    folder that others could plant files in is never read; the tables are
    then built in memory.
    """
    from .. import cache

    return cache.user_cache_dir()


def _cache_file(grammar: str) -> Path | None:
    """The cache file of this grammar, lark and Python version (None: no cache)."""
    import hashlib

    import lark

    folder = parser_cache_dir()
    if folder is None:
        return None
    key = "\n".join(["Lark.save", grammar, repr(sorted(_LARK_OPTIONS.items())), lark.__version__,
                     "%d.%d" % sys.version_info[:2]])
    return folder / f"bg-lark-{hashlib.sha256(key.encode('utf-8')).hexdigest()[:24]}.cache"


@lru_cache(maxsize=1)
def _parser() -> Lark:
    """The LALR parser of ``bg.lark``.

    Building the tables takes 0.1-0.2 s, a large part of a CLI call, so the
    built parser is cached (``Lark.save``/``Lark.load``) in a file of
    :func:`parser_cache_dir` whose name holds the hash of the grammar, the
    options, the lark version and the Python version.  A new file is written
    under a unique name and renamed into place, so concurrent processes never
    read a partial file.  Any failure to read or write it (read-only or missing
    home folder, a corrupt file) falls back to building the tables.
    """
    grammar = grammar_text()
    try:
        path = _cache_file(grammar)
    except (OSError, ValueError, RuntimeError):  # pragma: no cover - odd environments
        path = None
    if path is not None:
        try:
            with open(path, "rb") as fh:
                parser = Lark.load(fh)
            if isinstance(parser.options.postlex, _Postlex) and parser.options.propagate_positions:
                return parser
        except FileNotFoundError:
            pass
        except Exception:  # noqa: BLE001 - a bad cache file must never break parsing
            pass
    parser = Lark(grammar, postlex=_Postlex(), **_LARK_OPTIONS)
    if path is not None:
        tmp = path.with_name(f"{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
        try:
            path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
            with open(tmp, "wb") as fh:
                parser.save(fh)
            os.replace(tmp, path)  # atomic
        except Exception:  # noqa: BLE001 - not cached this time
            pass
        finally:
            try:
                tmp.unlink()
            except OSError:
                pass
    return parser


# ------------------------------------------------------------------ the table
@dataclass(frozen=True)
class _Ctx:
    """What the error-message rules look at."""

    kind: str            # "token" | "char" | "eof"
    token_type: str      # lark terminal name, "$END", or "" for a char
    token_text: str
    expected: frozenset[str]
    before: str          # text of the line before the error position
    after: str           # text of the line from the error position on
    line_text: str


@dataclass(frozen=True)
class Mistake:
    """One typical mistake: a predicate on the error context and a message."""

    name: str
    test: Callable[[_Ctx], bool]
    message: Callable[[_Ctx], str]
    examples: tuple[str, ...] = ()


def _exp(c: _Ctx, *names: str) -> bool:
    return any(n in c.expected for n in names)


_START_STMT = {"NAME", "NUMBER"}


def _written_unit(after: str) -> str:
    """The unit the user wrote after ``:`` or ``(`` (``input U : V = 1``), or a placeholder."""
    m = re.match(r"[:(]\s*([^\s=()\[\]\"]+)", after)
    return m.group(1) if m else "unit"

TYPICAL_MISTAKES: list[Mistake] = [
    Mistake("unit-not-in-brackets",
            lambda c: c.token_text in (":", "(") and re.search(r"\b(param|input)\s+\w+\s*$", c.before) is not None,
            lambda c: f"the unit of {'an input' if 'input' in c.before else 'a parameter'} is declared in "
                      f"brackets after the name: '{c.before.strip()} [{_written_unit(c.after)}] = ...' "
                      f"('{c.token_text}' is not allowed here)",
            ("model M {\n  input U : V = 1\n}", "model M {\n  param R(Ohm) = 1\n}")),
    Mistake("fat-arrow",
            lambda c: c.token_text in ("=", "=>") and c.after.startswith(("=>", "= >")),
            lambda c: "'=>' is not a bond arrow; write '->' (the half-arrow points where power flows)",
            ("model M {\n  a => b\n}",)),
    Mistake("spaced-or-long-arrow",
            lambda c: c.token_text in ("-", "--") and re.match(r"-+\s*>", c.after) is not None,
            lambda c: "malformed bond arrow; write '->' without spaces",
            ("model M {\n  a - > b\n}", "model M {\n  a --> b\n}")),
    Mistake("left-arrow",
            lambda c: c.after.startswith(("<-", "<=")),
            lambda c: "bonds are written tail -> head; '<-' is not supported, swap the two sides",
            ("model M {\n  a <- b\n}",)),
    Mistake("greater-than",
            lambda c: c.kind == "char" and c.after.startswith(">"),
            lambda c: "unexpected '>'; a bond arrow is written '->'",
            ("model M {\n  a > b\n}",)),
    Mistake("unterminated-string",
            lambda c: c.kind == "char" and c.after.startswith('"'),
            lambda c: "unterminated string (missing closing '\"')",
            ('model M {\n  param a = 1 "doc\n}',)),
    Mistake("dangling-arrow",
            lambda c: c.kind in ("token", "eof") and c.token_type in ("_NL", "$END", "RBRACE")
            and re.search(r"(->\|?|\|->)\s*$", c.before) is not None,
            lambda c: "a bond needs an element after the arrow",
            ("model M {\n  a ->\n}",)),
    Mistake("range",
            lambda c: re.match(r"\s*for\b", c.line_text) is not None and ".." not in c.line_text
            and " in " in c.before,
            lambda c: "a range is written 'first..last' (both ends included)",
            ("model M {\n  for i in 1:4 {\n  }\n}",)),
    Mistake("missing-in",
            lambda c: _exp(c, "IN") and c.token_type != "IN",
            lambda c: "a loop is written 'for i in 1..n { ... }'",
            ("model M {\n  for i 1..4 {\n  }\n}",)),
    Mistake("missing-equals",
            lambda c: _exp(c, "EQUAL") and c.token_type in ("NUMBER", "LPAR", "LSQB", "MINUS", "STRING_NOT"),
            lambda c: "missing '=' before the value",
            ("model M {\n  R r 10\n}", "model M {\n  param k 2\n}")),
    Mistake("missing-equals-name",
            lambda c: _exp(c, "EQUAL") and c.token_type == "NAME" and not _exp(c, "NAME"),
            lambda c: f"missing '=' before '{c.token_text}'",
            ("model M {\n  let x y\n}",)),
    Mistake("missing-body",
            lambda c: _exp(c, "LBRACE") and not _exp(c, "NAME", "EQUAL", "_NL"),
            lambda c: "expected '{' to open the block",
            ("model M\n  R r = 1\n}",)),
    Mistake("top-level-statement",
            lambda c: _exp(c, "COMPONENT_KW") and c.token_type in ("NAME", "NUMBER"),
            lambda c: "only 'import', 'data', 'let', 'component' and 'model' may appear at the top "
                      "of a file; put elements and bonds inside a 'model { ... }' block",
            ("R r = 1\n",)),
    Mistake("two-statements",
            lambda c: c.kind == "token" and _exp(c, "_NL") and c.token_type in ("NAME", "NUMBER")
            and not _exp(c, "EQUAL"),
            lambda c: f"unexpected '{c.token_text}': put each statement on its own line or separate them with ';'",
            ("model M {\n  R r = 1 C c = 2\n}",)),
    Mistake("missing-operand",
            lambda c: c.token_type in ("_NL", "RPAR", "RSQB", "COMMA", "$END", "RBRACE")
            and _exp(c, "NUMBER") and _exp(c, "LPAR"),
            lambda c: "expected an expression here",
            ("model M {\n  let x = 2 *\n}", "model M {\n  let x = [1, 2, ]\n}")),
]

_PRETTY = {
    "_NL": "end of line", "$END": "end of file", "NAME": "a name", "NUMBER": "a number",
    "STRING": "a string", "UNIT": "a unit", "ARROW": "'->'", "EQUAL": "'='", "LBRACE": "'{'",
    "RBRACE": "'}'", "LPAR": "'('", "RPAR": "')'", "LSQB": "'['", "RSQB": "']'", "COMMA": "','",
    "COLON": "':'", "DOT": "'.'", "PLUS": "'+'", "MINUS": "'-'", "STAR": "'*'", "SLASH": "'/'",
    "POW": "'^'", "COMPONENT_KW": "'component' or 'model'", "FIXED": "'fixed'",
}


def _pretty(name: str) -> str:
    if name in _PRETTY:
        return _PRETTY[name]
    low = name.lower()
    if low in RESERVED:
        return f"'{low}'"
    return name


def _describe_token(c: _Ctx) -> str:
    if c.token_type in ("_NL",):
        return "end of line"
    if c.token_type == "$END":
        return "end of file"
    return f"'{c.token_text}'"


def _generic(c: _Ctx) -> str:
    exp = sorted({_pretty(e) for e in c.expected if not e.startswith("__")})
    what = _describe_token(c) if c.kind != "char" else f"character '{c.token_text}'"
    if exp and len(exp) <= 6:
        return f"unexpected {what}; expected {', '.join(exp)}"
    return f"unexpected {what}"


# -------------------------------------------------------------- bracket check
_OPEN = {"(": ")", "[": "]", "{": "}"}
_CLOSE = {v: k for k, v in _OPEN.items()}


def _bracket_problem(text: str) -> tuple[str, int] | None:
    """Find an unbalanced bracket (ignoring strings and comments)."""
    stack: list[tuple[str, int]] = []
    i, n = 0, len(text)
    while i < n:
        ch = text[i]
        if ch == '"':
            j = i + 1
            while j < n and text[j] not in '"\n':
                j += 2 if text[j] == "\\" else 1
            i = j + 1
            continue
        if ch == "#" or text.startswith("//", i):
            while i < n and text[i] != "\n":
                i += 1
            continue
        if ch in _OPEN:
            stack.append((ch, i))
        elif ch in _CLOSE:
            if not stack:
                return f"unmatched '{ch}'", i
            op, pos = stack.pop()
            if _OPEN[op] != ch:
                return f"'{op}' is never closed (missing '{_OPEN[op]}')", pos
        i += 1
    if stack:
        op, pos = stack[-1]
        return f"'{op}' is never closed (missing '{_OPEN[op]}')", pos
    return None


def _brace_depth(text: str, line: int) -> int:
    """Depth of ``{`` nesting at the start of ``line`` (strings and comments skipped)."""
    depth = 0
    for k, lt in enumerate(text.split("\n"), start=1):
        if k >= line:
            break
        code = re.sub(r'"([^"\\\n]|\\.)*"', "", lt)
        code = re.split(r"#|//", code, maxsplit=1)[0]
        depth += code.count("{") - code.count("}")
    return depth


# -------------------------------------------------------------------- helpers
def _offset_to_linecol(text: str, offset: int) -> tuple[int, int]:
    line = text.count("\n", 0, offset) + 1
    col = offset - (text.rfind("\n", 0, offset) + 1) + 1
    return line, col


def _line_offsets(text: str) -> list[int]:
    offs = [0]
    for m in re.finditer("\n", text):
        offs.append(m.end())
    return offs


class _Source:
    def __init__(self, text: str, filename: str):
        self.text = text
        self.filename = filename
        self.lines = text.split("\n")
        # quote lines under errors only from .bg files (and strings): `bondgraph check
        # /etc/passwd` must not print the password file; text="" means "no quote"
        self.quote = text if filename.endswith(".bg") or filename.startswith("<") else ""

    def span(self, line: int, col: int, end_line: int | None = None,
             end_col: int | None = None) -> SourceSpan:
        return SourceSpan(self.filename, line, col, end_line, end_col, self.quote)

    def tok(self, t: Token) -> SourceSpan:
        return self.span(t.line, t.column, t.end_line, t.end_column)

    def meta(self, m) -> SourceSpan | None:
        if getattr(m, "empty", True):
            return None
        return self.span(m.line, m.column, m.end_line, m.end_column)


def _error_ctx(e: UnexpectedInput, text: str) -> tuple[_Ctx, int, int]:
    lines = text.split("\n")
    if isinstance(e, UnexpectedEOF) or (isinstance(e, UnexpectedToken) and e.token.type == "$END"):
        exp = frozenset(getattr(e, "expected", None) or getattr(e, "accepts", None) or ())
        if isinstance(e, UnexpectedToken):
            exp = frozenset(e.accepts or e.expected)
        # point just past the last non-blank character
        stripped = text.rstrip()
        line, col = _offset_to_linecol(text, len(stripped))
        lt = lines[line - 1] if line <= len(lines) else ""
        return _Ctx("eof", "$END", "", exp, lt[:col - 1], "", lt), line, col
    if isinstance(e, UnexpectedCharacters):
        line, col = e.line, e.column
        lt = lines[line - 1] if 0 < line <= len(lines) else ""
        ch = text[e.pos_in_stream] if e.pos_in_stream < len(text) else ""
        exp = frozenset(e.allowed or ())
        return _Ctx("char", "", ch, exp, lt[:col - 1], lt[col - 1:], lt), line, col
    assert isinstance(e, UnexpectedToken)
    tok = e.token
    exp = frozenset(e.accepts or e.expected or ())
    line = tok.line or 1
    col = tok.column or 1
    if tok.type == "_NL":
        # a newline token starts at the end of the line (possibly at a comment)
        pass
    lt = lines[line - 1] if 0 < line <= len(lines) else ""
    ttype = tok.type
    if ttype == "UNIT" and re.fullmatch(r"[A-Za-z_]\w*", str(tok)):
        ttype = "NAME"  # the fallback lexer may call a plain word a unit
    return _Ctx("token", ttype, str(tok), exp, lt[:col - 1], lt[col - 1:], lt), line, col


def _message(c: _Ctx) -> str:
    for m in TYPICAL_MISTAKES:
        try:
            if m.test(c):
                return m.message(c)
        except Exception:  # a rule must never break error reporting
            continue
    return _generic(c)


# ---------------------------------------------------------------- transformer
def _s(x) -> str:
    return str(x)


def _unquote(tok: Token) -> str:
    s = str(tok)[1:-1]
    return re.sub(r"\\(.)", lambda m: {"n": "\n", "t": "\t"}.get(m.group(1), m.group(1)), s)


class _ToAst(Transformer):
    """lark tree -> ast nodes.  Unit problems are collected, not raised."""

    def __init__(self, src: _Source):
        super().__init__(visit_tokens=False)
        self.src = src
        self.diags: list[Diagnostic] = []

    # helpers
    def _sp(self, meta) -> SourceSpan | None:
        return self.src.meta(meta)

    def _unit(self, tok: Token):
        try:
            u = parse_unit(str(tok))
        except UnitError as err:
            sp = self.src.span(tok.line, tok.column + err.offset, tok.end_line, tok.end_column)
            msg = err.message
            if "did you mean" not in msg:
                msg += " (to multiply, write '*')" if re.fullmatch(r"[A-Za-z_]\w*", str(tok)) else ""
            self.diags.append(Diagnostic(msg, sp))
            return 1.0, (0,) * 7
        return u.factor, u.dim.exps

    def _check_name(self, tok) -> None:
        if isinstance(tok, Token) and str(tok) in RESERVED:
            self.diags.append(Diagnostic(
                f"'{tok}' is a reserved word and cannot be used as a name", self.src.tok(tok)))

    # ---- expressions
    def _number(self, tok: Token) -> float:
        if len(tok) > MAX_NUMBER_CHARS:
            self.diags.append(Diagnostic(
                f"number literal of {len(tok)} characters (at most {MAX_NUMBER_CHARS})", self.src.tok(tok)))
            return 0.0
        return float(tok)

    def _string(self, tok: Token) -> str:
        if len(tok) - 2 > MAX_STRING_CHARS:
            sp = self.src.span(tok.line, tok.column, tok.line, tok.column + 1)
            self.diags.append(Diagnostic(
                f"string of {len(tok) - 2} characters (at most {MAX_STRING_CHARS})", sp))
            return ""
        return _unquote(tok)

    @v_args(meta=True)
    def number(self, meta, ch):
        t = ch[0]
        return ast.Number(self._number(t), str(t) if len(t) <= MAX_NUMBER_CHARS else "0",
                          span=self.src.tok(t))

    @v_args(meta=True)
    def quantity(self, meta, ch):
        num, unit = ch
        factor, dim = self._unit(unit)
        value = self._number(num) * factor  # inf when out of range: the elaborator says so
        return ast.Quantity(value, str(num), str(unit), factor, dim, span=self._sp(meta))

    @v_args(meta=True)
    def name(self, meta, ch):
        return ast.Name(str(ch[0]), span=self.src.tok(ch[0]))

    @v_args(meta=True)
    def call(self, meta, ch):
        return ast.Call(str(ch[0]), tuple(ch[1:]), span=self._sp(meta))

    @v_args(meta=True)
    def array(self, meta, ch):
        return ast.Array(tuple(ch), span=self._sp(meta))

    def _bin(op):
        @v_args(meta=True)
        def f(self, meta, ch):
            return ast.BinOp(op, ch[0], ch[-1], span=self._sp(meta))
        return f

    add = _bin("+")
    sub = _bin("-")
    mul = _bin("*")
    div = _bin("/")
    matmul = _bin("@")
    pow = _bin("^")

    @v_args(meta=True)
    def neg(self, meta, ch):
        return ast.UnaryOp("-", ch[0], span=self._sp(meta))

    @v_args(meta=True)
    def pos(self, meta, ch):
        return ch[0]

    @v_args(meta=True)
    def attr(self, meta, ch):
        return ast.Attr(ch[0], str(ch[1]), span=self._sp(meta))

    @v_args(meta=True)
    def index(self, meta, ch):
        return ast.Index(ch[0], tuple(ch[1:]), span=self._sp(meta))

    # ---- pieces
    @v_args(meta=True)
    def unit_decl(self, meta, ch):
        factor, dim = self._unit(ch[0])
        return ast.UnitDecl(str(ch[0]), factor, dim, span=self.src.tok(ch[0]))

    def doc(self, ch):
        return _Doc(self._string(ch[0]))

    @v_args(meta=True)
    def typed(self, meta, ch):
        return ast.PortType(str(ch[0]), ch[1] if len(ch) > 1 else None, span=self._sp(meta))

    @v_args(meta=True)
    def untyped(self, meta, ch):
        return ast.PortType(None, ch[0], span=self._sp(meta))

    def elem_type(self, ch):
        return ch[0]

    @v_args(meta=True)
    def inst_name(self, meta, ch):
        self._check_name(ch[0])
        return ast.InstName(str(ch[0]), tuple(ch[1:]), span=self._sp(meta))

    @v_args(meta=True)
    def ref(self, meta, ch):
        return ast.Ref(str(ch[0]), tuple(ch[1:]), span=self._sp(meta))

    def ref_attr(self, ch):
        return str(ch[0])

    def ref_index(self, ch):
        return ch[0]

    def kind(self, ch):
        return ch[0]  # the token

    @v_args(meta=True)
    def arg(self, meta, ch):
        self._check_name(ch[0])
        return ast.Arg(str(ch[0]), ch[1], span=self._sp(meta))

    def args(self, ch):
        return _Args(tuple(ch))

    def value(self, ch):
        return _Value(ch[0])

    @v_args(meta=True)
    def law_eq(self, meta, ch):
        return ast.LawEq(str(ch[0]), ch[1], span=self._sp(meta))

    def law(self, ch):
        return _Law(tuple(ch))

    def init(self, ch):
        return _Init(ch[0])

    def body(self, ch):
        return tuple(ch)

    def dotted_name(self, ch):
        return ".".join(str(c) for c in ch)

    # ---- statements
    @v_args(meta=True)
    def import_name(self, meta, ch):
        return ast.Import(ch[0], False, span=self._sp(meta))

    @v_args(meta=True)
    def import_file(self, meta, ch):
        return ast.Import(self._string(ch[0]), True, span=self._sp(meta))

    @v_args(meta=True)
    def data_stmt(self, meta, ch):
        self._check_name(ch[0])
        return ast.Data(str(ch[0]), self._string(ch[1]), span=self._sp(meta))

    @v_args(meta=True)
    def let_stmt(self, meta, ch):
        self._check_name(ch[0])
        return ast.Let(str(ch[0]), ch[1], span=self._sp(meta))

    @v_args(meta=True)
    def param_stmt(self, meta, ch):
        self._check_name(ch[0])
        name = str(ch[0])
        unit = next((c for c in ch if isinstance(c, ast.UnitDecl)), None)
        doc = next((c.text for c in ch if isinstance(c, _Doc)), None)
        exprs = [c for c in ch[1:] if isinstance(c, ast.Expr)]
        return ast.Param(name, unit, exprs[0], doc, span=self._sp(meta))

    @v_args(meta=True)
    def input_stmt(self, meta, ch):
        self._check_name(ch[0])
        name = str(ch[0])
        unit = next((c for c in ch if isinstance(c, ast.UnitDecl)), None)
        doc = next((c.text for c in ch if isinstance(c, _Doc)), None)
        exprs = [c for c in ch[1:] if isinstance(c, ast.Expr)]
        return ast.Input(name, unit, exprs[0] if exprs else None, doc, span=self._sp(meta))

    @v_args(meta=True)
    def port_stmt(self, meta, ch):
        self._check_name(ch[0])
        doc = next((c.text for c in ch if isinstance(c, _Doc)), None)
        return ast.Port(str(ch[0]), ch[1], ch[2], doc, span=self._sp(meta))

    @v_args(meta=True)
    def decl(self, meta, ch):
        kind_tok = ch[0]
        name = ch[1]
        typ = args = value = law = init = doc = None
        for c in ch[2:]:
            if isinstance(c, ast.PortType):
                typ = c
            elif isinstance(c, _Args):
                args = c.items
            elif isinstance(c, _Value):
                value = c.expr
            elif isinstance(c, _Law):
                law = c.eqs
            elif isinstance(c, _Init):
                init = c.expr
            elif isinstance(c, _Doc):
                doc = c.text
        return ast.Decl(str(kind_tok), name, typ, args, value, law, init, doc,
                        kind_span=self.src.tok(kind_tok), span=self._sp(meta))

    @v_args(meta=True)
    def connect(self, meta, ch):
        refs = tuple(c for c in ch if isinstance(c, ast.Ref))
        arrows = []
        fixed = False
        for c in ch:
            if isinstance(c, Token) and c.type == "ARROW":
                stroke = {"->": None, "->|": "head", "|->": "tail"}[str(c)]
                arrows.append(ast.Arrow(stroke, span=self.src.tok(c)))
            elif isinstance(c, Token) and c.type == "FIXED":
                fixed = True
        return ast.Connect(refs, tuple(arrows), fixed, span=self._sp(meta))

    @v_args(meta=True)
    def integrate_stmt(self, meta, ch):
        unit = next((c for c in ch if isinstance(c, ast.UnitDecl)), None)
        init = next((c.expr for c in ch if isinstance(c, _Init)), None)
        expr = [c for c in ch[1:] if isinstance(c, ast.Expr)][0]
        return ast.Integrate(ch[0], unit, expr, init, span=self._sp(meta))

    @v_args(meta=True)
    def signal_stmt(self, meta, ch):
        unit = next((c for c in ch if isinstance(c, ast.UnitDecl)), None)
        doc = next((c.text for c in ch if isinstance(c, _Doc)), None)
        expr = [c for c in ch[1:] if isinstance(c, ast.Expr)][0]
        return ast.Signal(ch[0], unit, expr, doc, span=self._sp(meta))

    @v_args(meta=True)
    def output_stmt(self, meta, ch):
        unit = next((c for c in ch if isinstance(c, ast.UnitDecl)), None)
        doc = next((c.text for c in ch if isinstance(c, _Doc)), None)
        expr = [c for c in ch[1:] if isinstance(c, ast.Expr)][0]
        return ast.Output(ch[0], unit, expr, doc, span=self._sp(meta))

    @v_args(meta=True)
    def for_stmt(self, meta, ch):
        self._check_name(ch[0])
        return ast.For(str(ch[0]), ch[1], ch[2], ch[3], span=self._sp(meta))

    @v_args(meta=True)
    def component(self, meta, ch):
        kw, name = ch[0], ch[1]
        doc = next((c.text for c in ch if isinstance(c, _Doc)), None)
        body = ch[-1]
        return ast.Component(str(name), str(kw) == "model", body, doc, span=self.src.tok(name))

    def start(self, ch):
        return tuple(ch)


@dataclass(frozen=True)
class _Doc:
    text: str


@dataclass(frozen=True)
class _Args:
    items: tuple


@dataclass(frozen=True)
class _Value:
    expr: object


@dataclass(frozen=True)
class _Law:
    eqs: tuple


@dataclass(frozen=True)
class _Init:
    expr: object


# ----------------------------------------------------------------------- parse
def _syntax_diag(e: UnexpectedInput, text: str, src: _Source) -> tuple[Diagnostic, int]:
    c, line, col = _error_ctx(e, text)
    msg = _message(c)
    width = len(c.token_text) if c.kind == "token" and c.token_type not in ("_NL", "$END") else 1
    return Diagnostic(msg, src.span(line, col, line, col + width)), line


def parse(text: str, filename: str = "<string>") -> ast.Module:
    """Parse ``.bg`` source text into an :class:`ast.Module`.

    Raises
    ------
    BgSyntaxError
        Holding one diagnostic per problem found (syntax errors and unknown units).
    """
    if not isinstance(text, str):
        raise BgSyntaxError(f"expected source text, got {type(text).__name__}")
    src = _Source(text, filename)
    diags: list[Diagnostic] = []
    work = text
    tree = None
    bracket_done = False
    for _ in range(MAX_ERRORS):
        try:
            tree = _parser().parse(work)
            break
        except UnexpectedInput as e:
            d, line = _syntax_diag(e, work, src)
            if not bracket_done:
                bp = _bracket_problem(work)
                if bp is not None:
                    msg, off = bp
                    bline, bcol = _offset_to_linecol(work, off)
                    if not (msg.startswith("unmatched") and
                            (d.span.line, d.span.column) < (bline, bcol)):
                        diags.append(Diagnostic(msg, src.span(bline, bcol, bline, bcol + 1)))
                        break
            diags.append(d)
            # recover: blank the offending line (keeping positions) and retry
            lines = work.split("\n")
            if not (1 <= line <= len(lines)):
                break
            bad = lines[line - 1]
            if any(ch in bad for ch in "{}()[]\"") or not bad.strip() or _brace_depth(work, line) == 0:
                break
            lines[line - 1] = " " * len(bad)
            work = "\n".join(lines)
            bracket_done = True
        except LarkError as e:  # pragma: no cover - defensive
            diags.append(Diagnostic(f"cannot parse: {e}", src.span(1, 1)))
            break
    if tree is None:
        raise BgSyntaxError(diagnostics=_dedupe(diags))
    deep = _too_deep(tree)
    if deep is not None:
        diags.append(Diagnostic(f"nested too deeply (more than {MAX_NESTING} levels of operators, "
                                f"calls or blocks); split the expression with 'let' or 'signal'",
                                src.meta(deep.meta) or src.span(1, 1)))
        raise BgSyntaxError(diagnostics=_dedupe(diags))
    tx = _ToAst(src)
    try:
        items = tx.transform(tree)
    except VisitError as e:  # pragma: no cover - defensive
        where = src.meta(e.obj.meta) if isinstance(e.obj, Tree) else None
        if where is None and isinstance(e.obj, Token) and e.obj.line:
            where = src.tok(e.obj)
        raise BgSyntaxError(f"cannot read this construct: {e.orig_exc}",
                            span=where or src.span(1, 1)) from None
    except RecursionError:  # pragma: no cover - _too_deep guards against it
        raise BgSyntaxError("nested too deeply", span=src.span(1, 1)) from None
    diags.extend(tx.diags)
    if diags:
        raise BgSyntaxError(diagnostics=_dedupe(diags))
    return ast.Module(filename, tuple(items), text, span=src.span(1, 1))


def _too_deep(tree: Tree) -> Tree | None:
    """The first subtree nested more than :data:`MAX_NESTING` levels deep, or None.

    Iterative, so the check itself cannot exhaust Python's recursion limit;
    the transformer and the elaborator, which recurse, then stay well within it.
    """
    stack = [(tree, 0)]
    while stack:
        node, depth = stack.pop()
        if depth > MAX_NESTING:
            return node
        for child in node.children:
            if isinstance(child, Tree):
                stack.append((child, depth + 1))
    return None


def _dedupe(diags: list[Diagnostic]) -> list[Diagnostic]:
    seen = set()
    out = []
    for d in diags:
        key = (d.message, d.span.line if d.span else None, d.span.column if d.span else None)
        if key not in seen:
            seen.add(key)
            out.append(d)
    out.sort(key=lambda d: (d.span.line, d.span.column) if d.span else (0, 0))
    return out
