"""``make pretrain``'s run for two builds side by side: the training time and what it trained.

Runs ``python -m compass.pretrain --seed S --quiet`` (the default run: the built-in world, 296
steps) for this build and for ``--baseline REF`` (a git worktree of REF under ``bench-data/``,
given this build's native extension, as ``benches/step_speed.py`` makes it), alternated, for each
seed. For each run: the wall time of the command, the training part (each step's seconds from
``metrics.csv``, summed: the loader's waits included, data generation and start-up not), the
mean loss of the last 20 steps and the final probes. The runs are deterministic per build and
seed; the times are not.

    python benches/pretrain_ab.py --baseline 8ab69c7 --seeds 0,1
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).parent))

from step_speed import REPO, worktree  # noqa: E402


def pretrain(python_dir: Path, out: Path, seed: int) -> float:
    """Runs the default pretraining into `out` with `python_dir` first on the path; its wall time."""
    env = {**os.environ, "PYTHONPATH": f"{python_dir}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    t = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "compass.pretrain", "--out", str(out), "--seed", str(seed), "--quiet"],
                          env=env, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise SystemExit(f"{python_dir}: pretraining failed:\n{done.stderr[-2000:]}")
    return time.perf_counter() - t


def summary(out: Path) -> dict[str, Any]:
    """The training seconds, the mean of the last 20 losses and the final probes of a run."""
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    batch = json.loads((out / "config.json").read_text())["data"]["loader"]["batch_size"]
    probes = {k.removeprefix("probe_"): float(v) for k, v in rows[-1].items()
              if k.startswith("probe_") and v and not k.endswith(("_const", "_random", "_seconds"))}
    return {"steps": len(rows), "train_s": sum(batch / float(r["clips_per_s"]) for r in rows),
            "loss_last20": statistics.mean(float(r["loss"]) for r in rows[-20:]), "probes": probes}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--baseline", required=True, help="the git ref to compare this build with")
    p.add_argument("--seeds", default="0,1", help="seeds, comma-separated (default 0,1)")
    args = p.parse_args()
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    builds = {f"baseline {args.baseline}": worktree(args.baseline), "this build": REPO / "python"}
    with tempfile.TemporaryDirectory(prefix="pretrain_ab_") as tmp:
        for i, seed in enumerate(seeds):
            for name in list(builds) if i % 2 == 0 else list(builds)[::-1]:
                out = Path(tmp) / f"{name.replace(' ', '_')}-{seed}"
                wall = pretrain(builds[name], out, seed)
                s = summary(out)
                probes = ", ".join(f"{k} {v:.3f}" for k, v in s["probes"].items())
                print(f"{name}, seed {seed}: {s['steps']} steps, wall {wall:.1f} s, training {s['train_s']:.1f} s, "
                      f"loss (mean of the last 20) {s['loss_last20']:.4f}, final probes: {probes}", flush=True)


if __name__ == "__main__":
    main()
