"""The README's generated tables are current."""

import pathlib

from jaxcsdac.report import config_keys_markdown

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def test_config_key_table_is_current():
    text = README.read_text()
    block = text.split("<!-- BEGIN results:config-keys -->\n", 1)[1].split(
        "\n<!-- END results:config-keys -->", 1)[0]
    assert block == config_keys_markdown(), "run: python -m jaxcsdac.report keys README.md"
