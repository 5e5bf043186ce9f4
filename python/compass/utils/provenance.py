"""Which code made a result: the commit a run records in its checkpoints' sidecars and a report
in its header."""

from __future__ import annotations

import subprocess
from collections.abc import Sequence
from pathlib import Path

__all__ = ["git_commit"]


def git_commit(ignore: Sequence[str | Path] = ()) -> str:
    """Which code runs, for a run's sidecars and the reports.

    The commit of the git checkout this package is tracked in (an editable install), ``-dirty``
    appended when tracked files differ from it (those under the folders `ignore` names left out:
    an experiment's own tracked results are not a change to the code that makes them); else the
    commit the native extension was built from, marked ``(built)`` (an installed wheel, or a copy
    of ``python/``: its Python can be newer than that build where only Python changed since); else
    ``unknown``.
    """
    here = Path(__file__).parent

    def git(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(["git", *args], capture_output=True, text=True, cwd=here, timeout=5, check=False)

    try:
        # Tracked here, not merely inside some repository (a virtualenv in a user's own project).
        if git("ls-files", "--error-unmatch", Path(__file__).name).returncode == 0:
            sha = git("rev-parse", "--short", "HEAD").stdout.strip()
            if sha:
                top = Path(git("rev-parse", "--show-toplevel").stdout.strip())
                left_out = [f":(top,exclude){Path(f).resolve().relative_to(top)}" for f in ignore
                            if Path(f).resolve().is_relative_to(top) and Path(f).resolve() != top]
                paths = [":(top)", *left_out] if left_out else []
                return f"{sha}-dirty" if git("diff", "--quiet", "HEAD", "--", *paths).returncode == 1 else sha
    except (OSError, subprocess.SubprocessError):
        pass
    from compass import _loader

    built = getattr(_loader, "__build_commit__", "unknown")
    return "unknown" if built == "unknown" else f"{built} (built)"
