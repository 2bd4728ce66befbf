"""Small source transformations of generated C, so that FMU sources compile
warning-free at ``-std=c99 -Wall -Wextra -pedantic`` with gcc and clang.

CasADi's code generator gives every function the full calling convention
``(arg, res, iw, w, mem)`` whether or not it uses each argument, which
``-Wextra`` reports as unused parameters.  Rather than silencing the warning
for whole files (which would hide real problems in the same files), each
generated function definition gets ``(void)name;`` for its parameters.
"""

from __future__ import annotations

import re

__all__ = ["mark_unused_parameters", "forward_function"]

# a one-line function definition as CasADi writes it:
#   static int casadi_f1(const casadi_real** arg, casadi_real** res, ..., int mem) {
#   CASADI_SYMBOL_EXPORT void name_release(int mem) {
_DEFINITION = re.compile(r"^(?P<head>[A-Za-z_][\w \t\*]*?\b[A-Za-z_]\w*)\((?P<params>[^()]*)\)"
                         r"\s*\{\s*$")
_KEYWORDS = {"if", "for", "while", "switch", "return", "sizeof", "else", "do"}


def _parameter_names(params: str) -> list[str]:
    names = []
    for p in params.split(","):
        p = re.sub(r"\[[^\]]*\]", "", p).strip()
        if not p or p == "void" or p == "...":
            continue
        m = re.search(r"([A-Za-z_]\w*)\s*$", p)
        if m and m.group(1) != p.replace("const", "").strip():   # has a type and a name
            names.append(m.group(1))
    return names


def mark_unused_parameters(src: str) -> str:
    """Insert ``(void)p;`` after the opening brace of each generated function.

    Parameters
    ----------
    src : str
        C source as written by ``casadi.CodeGenerator``.

    Returns
    -------
    str
        The same source; a function using a parameter is unaffected by the
        extra ``(void)p;`` (an expression statement without effect).
    """
    out = []
    for line in src.splitlines(keepends=True):
        out.append(line)
        m = _DEFINITION.match(line)
        if not m or line.startswith((" ", "\t")):
            continue
        words = m.group("head").split()
        if not words or words[-1] in _KEYWORDS or len(words) < 2:
            continue                       # a statement, not a definition
        names = _parameter_names(m.group("params"))
        if names:
            out.append("  " + " ".join(f"(void){n};" for n in names) + "\n")
    return "".join(out)


def forward_function(src: str, name: str, symbol: str) -> str | None:
    """Replace the body of the generated function ``name`` by a call of ``symbol``.

    CasADi writes each function a generated file calls as
    ``/* name:(inputs)->(outputs) */`` followed by ``static int casadi_fK(arg,
    res, iw, w, mem) {`` ... ``}``.  When the same function is generated in a
    file of its own (exported as ``symbol``, the same calling convention and
    work vectors), this keeps the call sites and makes the function's body
    one line, so that the two files compile in parallel.

    Returns
    -------
    str or None
        The new source, or None if ``name`` is not found exactly once in
        that form (then the caller keeps the source as it is).
    """
    pat = re.compile(r"^/\* " + re.escape(name) + r":\([^\n]*\*/\n"
                     r"(static int (casadi_f\d+)\(const casadi_real\*\* arg, casadi_real\*\* res, "
                     r"casadi_int\* iw, casadi_real\* w, int mem\) \{\n)(?:.*\n)*?\}\n", re.M)
    found = list(pat.finditer(src))
    if len(found) != 1:
        return None
    m = found[0]
    proto = (f"int {symbol}(const casadi_real** arg, casadi_real** res, casadi_int* iw, "
             "casadi_real* w, int mem);\n")
    body = f"{m.group(1)}  return {symbol}(arg, res, iw, w, mem);\n}}\n"
    head = src[m.start():m.start(1)]
    return src[:m.start()] + head.replace("*/\n", f"(in its own file) */\n{proto}", 1) + body + src[m.end():]
