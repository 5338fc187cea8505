"""Run benchmarks: `python -m bench` (all, default settings), `python -m bench protocol solver`, or one bench
with its own options: `python -m bench soak --minutes 10` (see `python -m bench soak --help`)."""

import importlib
import sys

BENCHES = ("protocol", "solver", "soak", "confidence", "rig", "training", "farm", "gpu")


def main(argv: list[str]) -> int:
    if argv and argv[0] in BENCHES and any(a.startswith("-") for a in argv[1:]):
        return importlib.import_module(f"bench.{argv[0]}").main(argv[1:]) or 0
    names = argv or [n for n in BENCHES if n != "gpu"]  # the GPU check runs only when asked for
    unknown = [n for n in names if n not in BENCHES]
    if unknown:
        print(f"unknown benchmark(s) {unknown}; choose from {list(BENCHES)}", file=sys.stderr)
        return 2
    for name in names:
        print(f"\n=== bench {name} ===", flush=True)
        importlib.import_module(f"bench.{name}").main([])
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
