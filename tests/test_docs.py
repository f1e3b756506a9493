"""The docs' generated tables are current, and the README stays a user's page: short, its
links resolving, no references to documents a user does not have."""

import pathlib
import re

from jaxcsdac.report import config_keys_markdown

ROOT = pathlib.Path(__file__).resolve().parents[1]


def block(text: str, name: str) -> str:
    return text.split(f"<!-- BEGIN results:{name} -->\n", 1)[1].split(
        f"\n<!-- END results:{name} -->", 1)[0]


def test_config_key_table_is_current():
    text = (ROOT / "docs" / "config.md").read_text()
    assert block(text, "config-keys") == config_keys_markdown(), (
        "run: python -m jaxcsdac.report keys docs/config.md")


def test_readme_is_a_users_page():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 200
    assert "SPEC" not in text and not re.search(r"\bissue\b", text, re.IGNORECASE)
    for link in re.findall(r"\]\(([^)#]+)\)", text):
        assert (ROOT / link).exists(), link


def test_docs_links_resolve():
    for page in (ROOT / "docs").glob("*.md"):
        for link in re.findall(r"\]\(([^)#:]+)\)", page.read_text()):
            assert (page.parent / link).exists(), f"{page.name}: {link}"
