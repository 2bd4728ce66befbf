"""README.md's code runs: every ```python block executes, every ```sh command exists."""

import re
import shlex

import pytest

from softpcc import cli
from helpers import ROOT

README = (ROOT / "README.md").read_text(encoding="utf-8")


def _blocks(lang: str) -> list[str]:
    return re.findall(rf"^```{lang}\n(.*?)^```", README, flags=re.S | re.M)


def test_readme_has_code_blocks():
    assert len(_blocks("python")) >= 1 and len(_blocks("sh")) >= 1


@pytest.mark.parametrize("i", range(len(_blocks("python"))))
def test_readme_python_block_runs(i, tmp_path, monkeypatch):
    """Each block runs top to bottom in a fresh namespace, from a directory that has
    the checkout's scenarios/ (the README's relative paths), writing only there."""
    (tmp_path / "scenarios").symlink_to(ROOT / "scenarios")
    monkeypatch.chdir(tmp_path)
    code = _blocks("python")[i]
    exec(compile(code, f"README.md python block {i + 1}", "exec"), {"__name__": "__readme__"})


def _commands(block: str) -> list[list[str]]:
    out = []
    for line in block.replace("\\\n", " ").splitlines():  # continuation lines joined
        line = line.split("#", 1)[0].strip()
        if line:
            out.append(shlex.split(line))
    return out


def test_readme_sh_commands_exist():
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices
    targets = set(re.findall(r"^([A-Za-z][\w-]*):", (ROOT / "Makefile").read_text(), flags=re.M))
    seen = 0
    for block in _blocks("sh"):
        for words in _commands(block):
            if words[0] == "make":
                assert all(t in targets for t in words[1:]), words
            elif words[0] == "softpcc":
                assert words[1] in sub, f"softpcc {words[1]}: no such command"
            else:
                pytest.fail(f"README sh block runs {words[0]!r}, neither make nor softpcc")
            seen += 1
    assert seen >= 2


def test_readme_command_table_names_real_commands():
    """The table 'command | does | Python': each `softpcc X` is a command, each Python
    function named there exists."""
    import importlib

    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices
    rows = re.findall(r"^\| `softpcc (\S+)[^|]*\| [^|]*\| `([\w.]+)", README, flags=re.M)
    assert len(rows) >= 6
    for cmd, func in rows:
        assert cmd.split()[0] in sub, cmd
        if func.endswith("."):  # `softpcc.bench.<kind>.run`: every kind's run
            for kind in next(a for a in sub[cmd.split()[0]]._actions if a.dest == "kind").choices:
                assert callable(importlib.import_module(f"{func}{kind.replace('-', '_')}").run), kind
            continue
        mod, _, name = func.rpartition(".")
        try:
            m = importlib.import_module(func)  # a module named in the table
            continue
        except ImportError:
            m = importlib.import_module(mod)
        assert callable(getattr(m, name)), func
