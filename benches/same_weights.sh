#!/usr/bin/env bash
# Are two builds' training loops the same computation? Runs a 12-step pretraining (probes every 6
# steps, checkpoints every 5), a 3-epoch racing fine-tune from it and a 12-step VO run with the
# Python package of each checkout, one thread, and compares every checkpoint's tensors (sha256),
# metrics.csv (timing columns aside), best.json and results.json.
#
#   benches/same_weights.sh OLD_CHECKOUT [NEW_CHECKOUT (default: this one)] [WORK (default: bench-data/same_weights)]
#
# Both checkouts need their built extension (python/compass/_loader*.so); .venv's Python runs both.
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
old="$(cd "$1" && pwd)"; new="$(cd "${2:-$here}" && pwd)"; work="${3:-$here/bench-data/same_weights}"
py="$here/.venv/bin/python"
mkdir -p "$work"
export OMP_NUM_THREADS=1
[ -d "$work/racing" ] || PYTHONPATH="$new/python" "$py" -m compass.synth racing --out "$work/racing" > /dev/null 2>&1
[ -d "$work/kitti" ] || PYTHONPATH="$new/python" "$py" -m compass.synth kitti --out "$work/kitti" > /dev/null 2>&1
for side in old new; do
  src="${!side}"; out="$work/$side"; rm -rf "$out"; mkdir -p "$out"
  (cd "$out" && export PYTHONPATH="$src/python" &&
   "$py" -m compass.pretrain --max-steps 12 --probe-every 6 --save-every 5 --threads 1 --out pre --quiet > pre.log &&
   "$py" -m compass.finetune racing --data "$work/racing" --checkpoint pre --out race --epochs 3 --threads 1 --quiet > race.log &&
   "$py" -m compass.finetune vo --data "$work/kitti" --out vo --steps 12 --save-every 5 --train 00 --val 01 --test 02 \
     --threads 1 --quiet > vo.log)
done
"$py" - "$work" <<'PY'
import csv, hashlib, json, sys
from pathlib import Path
from safetensors.numpy import load_file
work = Path(sys.argv[1])
def digest(p):
    t = load_file(str(p)); h = hashlib.sha256()
    for k in sorted(t):
        h.update(k.encode()); h.update(t[k].tobytes())
    return h.hexdigest()[:16]
def rows(p):
    return [{k: v for k, v in r.items() if k not in ("clips_per_s", "wait_share", "probe_seconds")} for r in csv.DictReader(open(p))]
same = True
for run in ("pre", "race", "vo"):
    old, new = work / "old" / run, work / "new" / run
    a = {p.name: digest(p) for p in sorted((old / "checkpoints").glob("*.safetensors"))}
    b = {p.name: digest(p) for p in sorted((new / "checkpoints").glob("*.safetensors"))}
    checks = {"weights": a == b, "metrics": rows(old / "metrics.csv") == rows(new / "metrics.csv")}
    for f in ("best.json", "results.json"):
        if (old / f).exists() or (new / f).exists():
            checks[f] = (old / f).exists() and (new / f).exists() and json.loads((old / f).read_text()) == json.loads((new / f).read_text())
    print(f"{run}: {len(a)} checkpoints; " + ", ".join(f"{k} {'same' if v else 'DIFFERENT'}" for k, v in checks.items()))
    same &= all(checks.values())
print("bit-identical" if same else "DIFFERENT")
sys.exit(0 if same else 1)
PY
