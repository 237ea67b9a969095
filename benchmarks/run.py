"""Run every benchmark and print each figure next to its goal: python benchmarks/run.py [--quick]."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
# (script, arguments, arguments with --quick)
BENCHMARKS = [
    ("bench_tick.py", [], []),
    ("bench_parser.py", [], []),
    ("bench_plant.py", [], []),
    ("bench_hil.py", [], ["--seconds", "60"]),
    ("bench_replay.py", [], ["--minutes", "6"]),
    ("bench_loop.py", [], ["--seconds", "10"]),
    ("drive_seeds.py", [], ["--seeds", "1"]),
    ("vehicles.py", [], ["--seeds", "2", "--duration", "300"]),
]


def main() -> int:
    quick = "--quick" in sys.argv[1:]
    failed = 0
    for script, args, quick_args in BENCHMARKS:
        path = HERE / script
        if not path.exists():
            continue
        print(f"== {script}", flush=True)
        rc = subprocess.call([sys.executable, str(path), *(quick_args if quick else args)])
        failed += rc != 0
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
