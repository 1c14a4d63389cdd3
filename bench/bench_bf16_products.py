"""The IVF search's bfloat16 products in their possible layouts, on this CPU, one thread.

`IvfIndex._scan` scores a block of bfloat16 residual rows against M queries, and `_search`
scores the centroids. Which layout is fast depends on the CPU (bfloat16 instructions or
not), so this measures them side by side in one process: a matrix-vector product per query,
the queries as the columns of the right side (block @ Q^T) and as the rows of the left side
(Q @ block^T, what the store uses for M > 1). Medians of --repeats calls.

    .venv/bin/python bench/bench_bf16_products.py      # -> bench/results/bf16_products.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from bench_query import cpu_name

from lang_splat_vdb.store import bf16_instructions

RESULTS = Path(__file__).resolve().parent / "results"


def median_ms(f, repeats: int) -> float:
    f()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        f()
        times.append(time.perf_counter() - t)
    return 1e3 * float(np.median(times))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rows", type=int, default=16384, help="rows of a block (IvfIndex.scan_rows)")
    ap.add_argument("--dim", type=int, default=512)
    ap.add_argument("--queries", default="1,2,4,8")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--out", default=str(RESULTS / "bf16_products.json"))
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    block = torch.randn(args.rows, args.dim).to(torch.bfloat16)
    out = {"cpu": cpu_name(), "torch": torch.__version__, "rows": args.rows, "dim": args.dim,
           "cpu_bf16_instructions": list(bf16_instructions()),
           "capability": torch.backends.cpu.get_cpu_capability(), "runs": []}
    for m in (int(v) for v in args.queries.split(",")):
        Q = torch.randn(m, args.dim).to(torch.bfloat16)
        Qt = Q.T.contiguous()
        row = {
            "queries": m,
            "mv_each_ms": median_ms(lambda Q=Q: [torch.mv(block, q) for q in Q], args.repeats),
            "queries_as_columns_ms": median_ms(lambda Qt=Qt: block @ Qt, args.repeats),
            "queries_as_rows_ms": median_ms(lambda Q=Q: Q @ block.T, args.repeats),
        }
        row["columns_over_rows"] = row["queries_as_columns_ms"] / row["queries_as_rows_ms"]
        out["runs"].append(row)
        print(f"{m} queries: mv each {row['mv_each_ms']:.2f} ms, as columns {row['queries_as_columns_ms']:.2f}, "
              f"as rows {row['queries_as_rows_ms']:.2f} (columns / rows {row['columns_over_rows']:.2f})", flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    print(f"-> {args.out} ({out['cpu']}, bfloat16 instructions: {out['cpu_bf16_instructions'] or 'none'})")
    return out


if __name__ == "__main__":
    main()
