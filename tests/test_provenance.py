"""A run names the code that made it: the checkout's commit (``-dirty`` when it differs), or,
with no checkout of its own beside the package, the commit its native extension was built from.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from compass import _loader
from compass.utils import provenance

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(shutil.which("git") is None, reason="needs git")


def _git(cwd: Path, *args: str) -> str:
    return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, check=True).stdout.strip()


def _built() -> str:
    return f"{_loader.__build_commit__} (built)" if _loader.__build_commit__ != "unknown" else "unknown"


def test_the_extension_records_a_commit_of_this_checkout() -> None:
    if not (REPO / ".git").exists():
        pytest.skip("not a git checkout")
    # Built here (make build), the extension cannot have missed the commit.
    assert _loader.__build_commit__ != "unknown"
    # The build may be older than HEAD (Python-only commits since), never a commit not in history.
    _git(REPO, "cat-file", "-e", f"{_loader.__build_commit__}^{{commit}}")


def test_an_editable_checkout_names_its_commit(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    repo = tmp_path / "repo"
    (repo / "compass" / "utils").mkdir(parents=True)
    module = repo / "compass" / "utils" / "provenance.py"
    module.write_text("# a tracked module\n")
    _git(repo, "init", "-q")
    _git(repo, "add", ".")
    _git(repo, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "one")
    monkeypatch.setattr(provenance, "__file__", str(module))
    sha = _git(repo, "rev-parse", "--short", "HEAD")
    assert provenance.git_commit() == sha
    module.write_text("# changed, not committed\n")
    assert provenance.git_commit() == f"{sha}-dirty"


def test_without_a_checkout_of_its_own_the_build_is_named(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    # A copy of python/ outside any repository.
    loose = tmp_path / "copy" / "compass"
    loose.mkdir(parents=True)
    (loose / "provenance.py").write_text("")
    monkeypatch.setattr(provenance, "__file__", str(loose / "provenance.py"))
    assert provenance.git_commit() == _built()
    # Installed into a virtualenv inside some other project's repository: not that project's commit.
    project = tmp_path / "project"
    site = project / ".venv" / "site-packages" / "compass"
    site.mkdir(parents=True)
    (site / "provenance.py").write_text("")
    (project / "README").write_text("someone else's project\n")
    _git(project, "init", "-q")
    _git(project, "add", "README")
    _git(project, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "theirs")
    monkeypatch.setattr(provenance, "__file__", str(site / "provenance.py"))
    assert provenance.git_commit() == _built()
