"""``python -m compass.experiments NAME --scale quick``: every experiment runs and fills its table;
a second call reuses what the first made."""

from __future__ import annotations

from pathlib import Path

import pytest

from compass.experiments.__main__ import main

NAMES = ("steering-table", "rgb-ablation", "drone-efficiency", "vo", "pretraining-study")


@pytest.fixture(scope="module")
def made(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp("experiments")
    out, work = base / "results", base / "work"
    for name in NAMES:
        assert main([name, "--scale", "quick", "--out", str(out), "--work", str(work), "--allow-dirty"]) == 0
    return out, work


@pytest.mark.parametrize("name", NAMES)
def test_every_cell_of_the_table_is_filled(made: tuple[Path, Path], name: str) -> None:
    out, _ = made
    text = (out / f"{name}.md").read_text()
    assert "command: `python -m compass.experiments" in text and "wall time" in text and "git " in text
    rows = [line for line in text.splitlines() if line.startswith("| ") and not line.startswith("| method")]
    assert len(rows) >= 4
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert all(cells) and not any("nan" in c for c in cells), row
    assert "no learning" in text or "Constant predictor" in text


def test_figures_and_reuse(made: tuple[Path, Path], capsys: pytest.CaptureFixture[str]) -> None:
    out, work = made
    assert (out / "rgb-ablation.png").stat().st_size > 0 and (out / "drone-efficiency.png").stat().st_size > 0
    runs = sorted((work / "quick" / "finetune").iterdir())
    table = (out / "steering-table.md").read_text().split("wall time")[1]
    assert main(["steering-table", "--scale", "quick", "--out", str(out), "--work", str(work), "--allow-dirty"]) == 0
    assert sorted((work / "quick" / "finetune").iterdir()) == runs  # nothing trained again
    assert (out / "steering-table.md").read_text().split("wall time")[1].split("\n", 1)[1] == table.split("\n", 1)[1]
