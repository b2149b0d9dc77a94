"""scripts/check_function_length.py: counts def-to-last-line, nested and methods too, and keeps
its allow-list honest (an entry that is no longer needed fails)."""

from __future__ import annotations

import importlib.util

from _badinput_util import ROOT

_spec = importlib.util.spec_from_file_location("check_function_length", ROOT / "scripts/check_function_length.py")
checker = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(checker)


def _function(name: str, lines: int, indent: str = "") -> str:
    body = "".join(f"{indent}    x = {i}\n" for i in range(lines - 1))
    return f"{indent}def {name}():\n{body}"


def test_counts_lines_of_functions_methods_and_nested(tmp_path):
    f = tmp_path / "m.py"
    f.write_text(
        _function("ok", 60)
        + _function("long", 61)
        + "class C:\n"
        + _function("method", 62, "    ")
        + "def outer():\n"
        + _function("inner", 61, "    ")
    )
    found = {name: n for name, _, n in checker.long_functions(f, 60)}
    assert found == {"long": 61, "C.method": 62, "outer": 62, "outer.inner": 61}


def test_allow_list_entries_pass_and_stale_ones_fail(tmp_path, capsys):
    (tmp_path / "m.py").write_text(_function("long", 61) + _function("short", 3))
    allow = tmp_path / "allow.txt"
    allow.write_text(f"# comment\n{tmp_path / 'm.py'}:long\n")
    assert checker.main([str(tmp_path / "m.py"), "--allow", str(allow)]) == 0
    allow.write_text(f"{tmp_path / 'm.py'}:long\n{tmp_path / 'm.py'}:short\n")
    assert checker.main([str(tmp_path / "m.py"), "--allow", str(allow)]) == 1
    assert "short: no longer over 60 lines" in capsys.readouterr().out
    assert checker.main([str(tmp_path / "m.py")]) == 1  # without the list, long fails


def test_the_product_code_passes_with_the_repository_allow_list():
    assert checker.main(["--allow", str(ROOT / "scripts/function_length_allow.txt")]) == 0
