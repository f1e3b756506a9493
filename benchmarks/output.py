"""What a benchmark leaves: NAME.json (every measurement, with its meta) and NAME.md (the
table that ``jaxcsdac.report`` copies into docs/), written side by side."""

from __future__ import annotations

import json
import os


def write_results(results_dir: str, name: str, payload: dict, md: str) -> None:
    """Writes ``results_dir``/NAME.json and NAME.md, and prints the table."""
    os.makedirs(results_dir, exist_ok=True)
    with open(os.path.join(results_dir, f"{name}.json"), "w") as f:
        json.dump(payload, f, indent=1)
    with open(os.path.join(results_dir, f"{name}.md"), "w") as f:
        f.write(md + "\n")
    print(md)
