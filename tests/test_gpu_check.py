"""``benches/gpu_check.sh --cpu``: the script a person with a GPU runs, checked on its CPU path
(the same steps, tiny: pretraining in bf16, channels-last and with torch.compile, the run
summary, the loader at 1 and 2 threads and the loader cores the fastest step needs)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_gpu_check_script_runs_on_the_cpu(tmp_path: Path) -> None:
    env = {**os.environ, "PY": sys.executable, "OUT": str(tmp_path / "check"), "OMP_NUM_THREADS": "1"}
    done = subprocess.run(["bash", str(ROOT / "benches/gpu_check.sh"), "--cpu"], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    out = done.stdout
    for line in ("== pretrain, bf16, eager", "== pretrain, bf16, channels-last", "== pretrain, bf16, torch.compile",
                 "== summary", "== the loader alone", "== loader cores to feed the fastest step"):
        assert line in out
    assert "bf16: 4 steps" in out and "bf16_compile: 4 steps" in out and "not a CUDA run" in out
    assert "bf16_channels_last: 4 steps" in out
    assert "scaling: 1 thread(s)" in out and "RESULT ratio_vs_best_dataloader=" in out
    assert re.search(r"about \d+ loader cores decoding, \d+ reading a prepared cache", out), out[-1500:]
    config = json.loads((tmp_path / "check" / "bf16_channels_last" / "config.json").read_text())
    assert config["layout"] == "channels-last"
