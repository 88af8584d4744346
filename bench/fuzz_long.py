"""A long fuzz run: the properties of test/system/test_fuzz.py with random seeds, for minutes.

    .venv/bin/python bench/fuzz_long.py --minutes 10 [--only yaml,session] [--batch 2000]

Each round runs every property once with ``--batch`` examples and a fresh random seed
(printed, so a failure can be replayed with ``--seed``), until the time is up. Prints,
per property, the examples run and the failures found (with the falsifying example),
and exits 1 if anything failed. Never part of the test suite.
"""

from __future__ import annotations

import argparse
import random
import sys
import time
import traceback
from pathlib import Path

from hypothesis import HealthCheck, Phase, given, seed, settings

_TEST = Path(__file__).resolve().parent.parent / "test"
sys.path[:0] = [str(_TEST / "system"), str(_TEST)]  # test_fuzz.py and the helpers it imports

import test_fuzz  # noqa: E402  (the registry of properties; path set above)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--batch", type=int, default=2000, help="examples per property per round")
    ap.add_argument("--only", default="", help="comma-separated substrings of property names")
    ap.add_argument("--seed", type=int, help="replay one seed (one round)")
    args = ap.parse_args(argv)

    wanted = [w for w in args.only.split(",") if w]
    props = {name: p for name, p in test_fuzz.PROPERTIES.items()
             if not wanted or any(w in name for w in wanted)}
    counts = dict.fromkeys(props, 0)
    failures: dict[str, list[str]] = {name: [] for name in props}
    deadline = time.monotonic() + 60.0 * args.minutes
    rng = random.Random()
    rounds = 0
    t0 = time.monotonic()
    while True:
        rounds += 1
        for name, (fn, strategies) in props.items():
            if time.monotonic() > deadline and args.seed is None:
                break
            s = args.seed if args.seed is not None else rng.randrange(2**32)
            test = seed(s)(settings(max_examples=args.batch, deadline=None, database=None,
                                    derandomize=False,
                                    phases=(Phase.generate, Phase.shrink),
                                    suppress_health_check=list(HealthCheck))(
                given(**strategies)(fn)))
            try:
                test()
                counts[name] += args.batch
            except Exception:
                failures[name].append(f"seed {s}:\n{traceback.format_exc(limit=3)}")
                print(f"FAIL {name} (seed {s})", flush=True)
        elapsed = time.monotonic() - t0
        print(f"round {rounds}: {elapsed / 60:.1f} min, "
              f"{sum(counts.values())} examples", flush=True)
        if args.seed is not None or time.monotonic() > deadline:
            break
    print(f"\n{'property':<80} {'examples':>9} {'failures':>8}")
    for name in props:
        print(f"{name:<80} {counts[name]:>9} {len(failures[name]):>8}")
    print(f"total {sum(counts.values())} examples in {(time.monotonic() - t0) / 60:.1f} min, "
          f"{sum(len(f) for f in failures.values())} failures")
    for name, fails in failures.items():
        for f in fails:
            print(f"\n=== {name} {f}")
    return 1 if any(failures.values()) else 0


if __name__ == "__main__":
    sys.exit(main())
