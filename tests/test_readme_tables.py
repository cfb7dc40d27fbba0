"""scripts/readme_tables.py writes only between the README's markers."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
spec = importlib.util.spec_from_file_location("readme_tables", ROOT / "scripts" / "readme_tables.py")
readme_tables = importlib.util.module_from_spec(spec)
spec.loader.exec_module(readme_tables)


def test_block_replaces_only_what_is_between_the_markers():
    text = f"head\n{readme_tables.START}\nold table\n{readme_tables.END}\ntail\n"
    out = readme_tables.replace_between_markers(text, "| new |")
    assert out == f"head\n{readme_tables.START}\n| new |\n{readme_tables.END}\ntail\n"
    assert readme_tables.replace_between_markers(out, "| new |") == out


def test_one_marker_alone_is_an_error():
    with pytest.raises(ValueError, match="only one of the markers"):
        readme_tables.replace_between_markers(f"x\n{readme_tables.START}\n", "y")


def test_readme_keeps_its_set_up_commands_first_and_has_the_markers():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert lines[0] == "# bwim — bridge weigh-in-motion on CasADi"
    assert lines[3].startswith("python3 -m venv .venv && . .venv/bin/activate && pip install . && bwim weigh")
    assert lines[4].startswith("python3 -m venv .venv && . .venv/bin/activate && pip install '.[test]'")
    text = "\n".join(lines)
    assert text.count(readme_tables.START) == 1 and text.count(readme_tables.END) == 1


def test_one_speed_table_is_replaced_alone():
    S, E = readme_tables.START, readme_tables.END
    text = (f"head\n{S}\n### Measured speed\n\n**A** (`python scripts/a.py --x`):\n\n```text\nold a\n```\n\n"
            f"**B** (`python scripts/b.py --y`):\n\n```text\nold b\n```\n{E}\ntail\n")
    out = readme_tables.replace_speed_section(text, "B", "b.py", "**B** (`python scripts/b.py --z`):\n\n```text\nnew b\n```")
    assert out == text.replace("**B** (`python scripts/b.py --y`):\n\n```text\nold b\n```",
                               "**B** (`python scripts/b.py --z`):\n\n```text\nnew b\n```")
    with pytest.raises(ValueError, match="no speed table of scripts/c.py"):
        readme_tables.replace_speed_section(text, "C", "c.py", "x")


def test_a_new_table_of_a_script_goes_after_its_last_table():
    S, E = readme_tables.START, readme_tables.END
    text = (f"head\n{S}\n**A** (`python scripts/a.py --x`):\n\n```text\nold a\n```\n\n"
            f"**B** (`python scripts/b.py --y`):\n\n```text\nold b\n```\n{E}\ntail\n")
    new = "**A2** (`python scripts/a.py --w`):\n\n```text\nnew a2\n```"
    out = readme_tables.replace_speed_section(text, "A2", "a.py", new)
    assert out == text.replace("old a\n```\n", "old a\n```\n\n" + new + "\n", 1)
    assert readme_tables.replace_speed_section(out, "A2", "a.py", new) == out


def test_the_readme_has_one_table_of_each_speed_script():
    text = (ROOT / "README.md").read_text()
    for title, name, _, _ in readme_tables.SPEED_SCRIPTS:
        assert text.count(f"**{title}**") == 1, title
        assert readme_tables.replace_speed_section(text, title, name, "SECTION").count("SECTION") == 1


def test_the_accuracy_section_is_replaced_alone():
    S, E = readme_tables.START, readme_tables.END
    text = (f"head\n{S}\n### Measured accuracy\n\nold stamp\n\n| old |\n\n### Measured speed\n\n"
            f"**A** (`python scripts/a.py --x`):\n\n```text\nold a\n```\n{E}\ntail\n")
    out = readme_tables.replace_accuracy_section(text, "### Measured accuracy\n\nnew\n")
    assert out == text.replace("### Measured accuracy\n\nold stamp\n\n| old |\n\n", "### Measured accuracy\n\nnew\n\n")
    with pytest.raises(ValueError, match="followed by"):
        readme_tables.replace_accuracy_section(f"{S}\n### Measured speed\n{E}", "x")
