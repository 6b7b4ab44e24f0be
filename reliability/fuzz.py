"""`make fuzz`: a mutational fuzz run of every parser that reads outside input, with counts per outcome.

    .venv/bin/python reliability/fuzz.py                 # 100,000 inputs per parser (a few minutes)
    .venv/bin/python reliability/fuzz.py --n 5000 --targets xela_frames sidecar

Inputs grow from valid seeds (reliability/mutate.py); an input whose outcome was never seen before joins
the corpus, so later mutations start from it. Reports, per parser: inputs tried, accepted, rejections by
type (the parser's own typed errors or counters), property violations and unhandled exceptions (both
must be 0), with the first example of each failure (hex) kept in the JSON report.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import random
import sys
import time
import traceback
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script: make the `reliability` package importable
    sys.path.insert(0, str(ROOT))

from reliability.fuzz_targets import TARGETS, PropertyViolationError  # noqa: E402

DEFAULT_N = 100_000
RESULTS = ROOT / "reliability" / "results"
MAX_CORPUS = 256
MAX_EXAMPLES = 3


def _failure_kind(e: BaseException) -> str:
    """Failures grouped by exception type and the innermost line that raised it (messages vary per input)."""
    tb = traceback.extract_tb(e.__traceback__)
    where = f"{Path(tb[-1].filename).name}:{tb[-1].lineno}" if tb else "?"
    return f"{type(e).__name__} at {where}"


def fuzz_target(name: str, n: int, seed: int = 0) -> dict:
    """Run `n` mutated inputs through one target; the figures as a JSON-able dict."""
    target = TARGETS[name]()
    rng = random.Random(f"{name}-{seed}")
    corpus = list(target.seeds)
    outcomes: Counter[str] = Counter()
    failures: Counter[str] = Counter()
    examples: dict[str, list[dict]] = {}
    t0 = time.perf_counter()
    try:
        for i in range(n):
            # Seeds themselves first, then mutations of the corpus.
            data = corpus[i] if i < len(target.seeds) else target.mutate(rng, rng.choice(corpus), corpus)
            try:
                label = target.run(data)
            except PropertyViolationError as e:
                label, kind, exc = "failure:property", _failure_kind(e), e
            except Exception as e:  # RecursionError included: every escape is a finding
                label, kind, exc = "failure:unhandled", _failure_kind(e), e
            else:
                kind = exc = None
            if kind is not None:
                failures[kind] += 1
                ex = examples.setdefault(kind, [])
                if len(ex) < MAX_EXAMPLES:
                    ex.append(
                        {
                            "input_hex": data[:4096].hex(),
                            "traceback": "".join(traceback.format_exception(exc, limit=-8))[-4000:],
                        }
                    )
            if label not in outcomes and len(corpus) < MAX_CORPUS and not label.startswith("failure"):
                corpus.append(data)
            outcomes[label] += 1
    finally:
        target.close()
    elapsed = time.perf_counter() - t0
    unhandled = sum(v for k, v in outcomes.items() if k == "failure:unhandled")
    violations = sum(v for k, v in outcomes.items() if k == "failure:property")
    return {
        "target": name,
        "inputs": n,
        "seconds": round(elapsed, 2),
        "inputs_per_s": round(n / elapsed, 1) if elapsed else None,
        "accepted": sum(v for k, v in outcomes.items() if k.startswith("accepted") or k == "handled"),
        "rejected": {k.split(":", 1)[1]: v for k, v in sorted(outcomes.items()) if k.startswith("rejected:")},
        "property_violations": violations,
        "unhandled_exceptions": unhandled,
        "failures": dict(failures),
        "examples": examples,
        "target_stats": target.stats(),
    }


def _worker(args: tuple[str, int, int]) -> dict:
    return fuzz_target(*args)


def print_table(results: list[dict]) -> None:
    print(f"\n{'parser':<18} {'inputs':>9} {'accepted':>9} {'rejected':>9} {'unhandled':>9} {'props':>6} {'/s':>8}")
    for r in results:
        rej = sum(r["rejected"].values())
        print(
            f"{r['target']:<18} {r['inputs']:>9,} {r['accepted']:>9,} {rej:>9,} {r['unhandled_exceptions']:>9} "
            f"{r['property_violations']:>6} {r['inputs_per_s'] or 0:>8,.0f}"
        )
    for r in results:
        top = ", ".join(f"{k} {v:,}" for k, v in sorted(r["rejected"].items(), key=lambda kv: -kv[1])[:8])
        print(f"  {r['target']}: rejections by type: {top or 'none'}")
        for kind, count in r["failures"].items():
            print(f"  {r['target']}: FAILURE x{count}: {kind}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Fuzz every tasa-data parser with mutated valid inputs.")
    ap.add_argument("--n", type=int, default=DEFAULT_N, help=f"inputs per parser (default {DEFAULT_N:,})")
    ap.add_argument("--targets", nargs="*", default=list(TARGETS), help=f"parsers to fuzz: {', '.join(TARGETS)}")
    ap.add_argument("--seed", type=int, default=0, help="random seed (runs are reproducible)")
    ap.add_argument("--jobs", type=int, default=min(2, multiprocessing.cpu_count()), help="parallel processes")
    ap.add_argument("--json", default=str(RESULTS / "fuzz.json"), help="where to write the report ('' for none)")
    args = ap.parse_args(argv)
    unknown = [t for t in args.targets if t not in TARGETS]
    if unknown:
        print(f"fuzz.py: error: unknown targets {unknown}; choose from {', '.join(TARGETS)}", file=sys.stderr)
        return 2
    t0 = time.monotonic()
    jobs = [(t, args.n, args.seed) for t in args.targets]
    if args.jobs > 1 and len(jobs) > 1:
        with multiprocessing.get_context("spawn").Pool(args.jobs) as pool:
            results = pool.map(_worker, jobs, chunksize=1)
    else:
        results = [_worker(j) for j in jobs]
    print_table(results)
    total_unhandled = sum(r["unhandled_exceptions"] + r["property_violations"] for r in results)
    print(
        f"\nfuzz: {sum(r['inputs'] for r in results):,} inputs over {len(results)} parsers in "
        f"{time.monotonic() - t0:.0f} s; {total_unhandled} unhandled exceptions or property violations"
    )
    if args.json:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        report = {"kind": "fuzz", "seed": args.seed, "n_per_target": args.n, "results": results}
        out.write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
        print(f"fuzz: report in {out}")
    return 1 if total_unhandled else 0


if __name__ == "__main__":
    raise SystemExit(main())
