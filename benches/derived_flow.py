"""What flow derived from depth and poses costs against reading TartanAir's flow files, and
what it saves on disk.

Run: ``python benches/derived_flow.py`` (``make bench-flow``; about a minute on 2 cores). It
writes a built-in world at TartanAir's 640x480 (its flow files are exact, so both sources give
the same batches), then times the loader on the same clips with ``flow_source="files"`` and
``"depth_pose"`` in interleaved rounds, at 2 threads: clips of 8 steps x {RGB, depth, flow} to
128x128, batches of 8 (the loader benchmark's setting), and flow alone. Prints clips/s and CPU
seconds a clip for each, and the bytes the flow files take per frame pair.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import tempfile
import time
from pathlib import Path

from compass import _loader
from compass.synth import TartanAirSpec, write_tartanair


def cpu_seconds() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def one_epoch(ds: _loader.Dataset, modalities: list[str], source: str, threads: int) -> tuple[float, float, int]:
    loader = _loader.ClipLoader(ds, modalities=modalities, batch_size=8, num_blocks=8, size=(128, 128),
                                num_threads=threads, flow_source=source, shuffle=False, seed=0)
    clips = 0
    t, c = time.perf_counter(), cpu_seconds()
    for batch in loader:
        clips += batch["traj_index"].shape[0]
    wall, cpu = time.perf_counter() - t, cpu_seconds() - c
    loader.close()
    return wall, cpu, clips


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=40, help="frames per trajectory (2 trajectories)")
    p.add_argument("--rounds", type=int, default=3, help="interleaved rounds of both sources")
    p.add_argument("--threads", type=int, default=2, help="loader threads")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "world"
        spec = TartanAirSpec(envs=("city", "forest"), difficulties=("Easy",), frames=args.frames, size=(480, 640))
        write_tartanair(root, spec, progress=False)
        flow_files = [f for f in root.rglob("flow/*.npy")]
        pairs = len(flow_files) // 2
        print(f"flow files: {sum(f.stat().st_size for f in flow_files) / pairs / 2**20:.2f} MB per frame pair "
              f"({pairs} pairs of 640x480)")
        ds = _loader.Dataset(root)
        for modalities in (["rgb", "depth", "flow"], ["flow"]):
            rates: dict[str, list[float]] = {"files": [], "depth_pose": []}
            cpus: dict[str, list[float]] = {"files": [], "depth_pose": []}
            for _ in range(args.rounds):
                for source in rates:
                    wall, cpu, clips = one_epoch(ds, modalities, source, args.threads)
                    rates[source].append(clips / wall)
                    cpus[source].append(cpu / clips)
            for source in rates:
                print(f"{'+'.join(modalities)} flow_source={source}: {statistics.median(rates[source]):.1f} clips/s "
                      f"(rounds {', '.join(f'{r:.1f}' for r in rates[source])}), "
                      f"{statistics.median(cpus[source]):.4f} CPU s a clip")
            ratio = statistics.median(rates["depth_pose"]) / statistics.median(rates["files"])
            print(f"{'+'.join(modalities)}: derived / files = {ratio:.2f}")


if __name__ == "__main__":
    main()
