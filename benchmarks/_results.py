"""What every benchmark script does last: write its results as JSON and say where."""

import json
from pathlib import Path


def write_results(path, results: dict) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    print(f"wrote {out}")
    return out
