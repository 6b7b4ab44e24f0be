"""Run every benchmarks/bench_*.py in its own process and print one summary table of all figures."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _reliability_rows() -> list[dict]:
    """The latest fuzz, crash-trial and soak figures (make fuzz / crash-trials / soak), if any were run."""
    sys.path.insert(0, str(HERE.parent))
    try:
        from reliability.summary import reliability_rows
    except ImportError:
        return []
    return list(reliability_rows())


def _print_rows(rows: list[dict]) -> None:
    for r in rows:
        v = r["value"]
        shown = f"{v:,.3f}" if isinstance(v, float) else str(v)
        print(f"{r['bench']:<14} {r['name']:<46} {shown:>14} {r['unit']:<10} {r['goal']}")


def main() -> int:
    argv = sys.argv[1:]
    # `run_all.py record -- --pass_s 30`: what follows `--` goes to each chosen bench (make bench BENCH_ARGS=...).
    extra = argv[argv.index("--") + 1 :] if "--" in argv else []
    only = argv[: argv.index("--")] if "--" in argv else argv
    scripts = sorted(HERE.glob("bench_*.py"))
    if only:
        scripts = [s for s in scripts if any(o in s.stem for o in only)]
    failed: list[str] = []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "figures.jsonl"
        env = {**os.environ, "TASA_BENCH_JSON": str(out), "HF_HUB_OFFLINE": "1"}
        for script in scripts:
            t0 = time.monotonic()
            print(f"\n### {script.name}", flush=True)
            rc = subprocess.call([sys.executable, str(script), *extra], env=env)
            print(f"### {script.name}: {'ok' if rc == 0 else f'FAILED (exit {rc})'} in {time.monotonic() - t0:.0f} s")
            if rc != 0:
                failed.append(script.name)
        rows = [json.loads(line) for line in out.read_text().splitlines()] if out.exists() else []
    print("\n" + "=" * 100 + "\nSUMMARY (all figures measured in this run)\n" + "=" * 100)
    _print_rows(rows)
    earlier = _reliability_rows()
    if earlier:
        print("\n" + "=" * 100 + "\nLATEST RELIABILITY FIGURES (earlier fuzz / crash-trials / soak runs, not this one)")
        print("=" * 100)
        _print_rows(earlier)
    if failed:
        print(f"\nfailed benchmarks: {', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
