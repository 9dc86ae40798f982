"""The package version and the code version that datasets and models record (a leaf module:
every layer may import it, it imports nothing of echomark)."""

from __future__ import annotations

from functools import lru_cache

__version__ = "0.1.0"


@lru_cache(maxsize=1)
def code_version() -> str:
    """The package version, plus the git commit (and ``.dirty``) when run from a checkout: what
    datasets and models record as the code that made them.

    Asked once per process and remembered: a long build or training records the code it loaded,
    not whatever the checkout holds by the time it finishes (the modules that record it ask at
    import).

    >>> code_version().startswith(__version__)
    True
    """
    import subprocess
    from pathlib import Path

    here = Path(__file__).resolve().parent
    checkout = here.parent.parent  # src/echomark -> the repository, when run from a checkout
    # git runs only in echomark's own checkout (its pyproject names it), never in whatever
    # repository an installed package happens to sit in
    try:
        if "name = \"echomark\"" not in (checkout / "pyproject.toml").read_text():
            return __version__
    except OSError:
        return __version__
    try:
        commit = subprocess.run(["git", "-C", str(here), "rev-parse", "--short=12", "HEAD"], capture_output=True,
                                text=True, timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return __version__
    return f"{__version__}+g{commit}" + (".dirty" if dirty else "") if commit else __version__
