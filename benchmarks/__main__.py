"""All benchmarks in one process: ``python -m benchmarks [--quick] [--out FILE.json]``.

Runs the reference engine, the observer, identification, the scaling curves, the whole-process
CLI against the plain scipy script (:mod:`benchmarks.cli`) and an operating grid in one call
against its points one by one (:mod:`benchmarks.grid`) on the same
machine in one run, prints a table and writes a JSON list of records (one per job; keys
``job``, ``afrjax_s``, ``peer_s``, ``ratio`` and more) plus ``scaling.png`` beside it.
"""
from __future__ import annotations

import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")

import argparse  # noqa: E402
import datetime  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

SUITES = ("engine", "observer", "identify", "scaling", "cli", "grid")
#: left out of ``--quick`` unless named with ``--only`` (the grid job identifies 15 points twice
#: each way: minutes even when quick)
NOT_QUICK = ("grid",)


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "-" if v is None else str(v)


def table(records: list[dict]) -> str:
    cols = ("job", "afrjax_s", "peer_s", "ratio", "first_call_s", "peak_mem_mb")
    rows = [cols] + [tuple(_fmt(r.get(c)) for c in cols) for r in records]
    w = [max(len(r[i]) for r in rows) for i in range(len(cols))]
    return "\n".join("  ".join(c.ljust(w[i]) if i == 0 else c.rjust(w[i]) for i, c in enumerate(r)) for r in rows)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="small sizes (under two minutes; without the grid suite "
                                                         "unless --only names it)")
    p.add_argument("--smoke", action="store_true", help="the smallest sizes, as --quick with fewer repeats: "
                                                        "every job runs and the JSON is complete, the numbers "
                                                        "mean little (the test suite's check of the harness; "
                                                        "without the grid suite unless --only names it)")
    p.add_argument("--out", default="benchmarks/results.json", help="JSON file to write (refuses to overwrite "
                                                                      "unless --force)")
    p.add_argument("--force", action="store_true")
    p.add_argument("--only", nargs="*", choices=SUITES, help="run only these suites")
    args = p.parse_args(argv)
    out = Path(args.out)
    if out.exists() and not args.force:
        print(f"benchmarks: error: {out}: exists; pass --force to overwrite it", file=sys.stderr)
        return 2
    out.parent.mkdir(parents=True, exist_ok=True)
    import importlib

    from afrjax._jax import enable_compilation_cache

    enable_compilation_cache()
    records, t0 = [], time.perf_counter()
    quick = "smoke" if args.smoke else args.quick  # each suite's run(quick=...): False, True or "smoke"
    names = args.only or [n for n in SUITES if not (quick and n in NOT_QUICK)]
    for name in names:
        t = time.perf_counter()
        mod = importlib.import_module(f"benchmarks.{name}")
        recs = mod.run(quick=quick, out_dir=str(out.parent)) if name == "scaling" else mod.run(quick=quick)
        for r in recs:
            r.setdefault("suite", name)
        records += recs
        print(f"[{name}: {time.perf_counter() - t:.1f} s]", file=sys.stderr, flush=True)
    meta = {"job": "machine", "afrjax_s": None, "peer_s": None, "ratio": None,
            "date": datetime.datetime.now().isoformat(timespec="seconds"), "platform": platform.platform(),
            "cpu_count": os.cpu_count(), "devices": [str(d) for d in jax.devices()], "jax": jax.__version__,
            "quick": bool(quick), "smoke": args.smoke, "wall_s": time.perf_counter() - t0}
    records.append(meta)
    from afrjax.io import write_json

    write_json(out, records, force=args.force)
    print(table([r for r in records if r["job"] != "machine"]))
    print(f"wrote {out} ({meta['wall_s']:.0f} s, {meta['platform']}, {meta['cpu_count']} CPUs)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
