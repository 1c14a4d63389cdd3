"""The IVF search's products of bfloat16 rows with queries, each way it can compute them,
on this CPU, one thread.

`IvfIndex._scan` scores a block of bfloat16 residual rows against M queries. Which way is
fast depends on the CPU (bfloat16 instructions or not), so this measures them side by side
in one process, interleaved: in bfloat16, a matrix-vector product per query, the queries as
the columns of the right side (block @ Q^T, what the store uses with bfloat16 instructions)
and as the rows of the left side (Q @ block^T); and float32 products of the rows widened to
float32, by the store's scan kernel (`lang_splat_vdb.scan_kernel`, what it uses without) and
by torch a block at a time (`store._torch_widened_products`, where the kernel cannot be
built). Then a query's scattered candidate rows (every --gather-every-th row): read in
place by the kernel, against torch gathering them into a block for a matrix-vector product
each 1,024 rows (`store._gathered_mv`, `IvfIndex._above` without the kernel). Medians of
--repeats rounds.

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

from lang_splat_vdb import scan_kernel
from lang_splat_vdb.store import (
    IvfIndex,
    _gathered_mv,
    _torch_widened_products,
    bf16_instructions,
)

RESULTS = Path(__file__).resolve().parent / "results"


def median_ms(ways: dict, repeats: int) -> dict[str, float]:
    """Median milliseconds of each way, the ways called in turn within each round."""
    times = {k: [] for k in ways}
    for f in ways.values():
        f()
    for _ in range(repeats):
        for k, f in ways.items():
            t = time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t)
    return {k: 1e3 * float(np.median(v)) for k, v in times.items()}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rows", type=int, default=16384, help="rows of a block (IvfIndex.scan_rows)")
    ap.add_argument("--dim", type=int, default=512)
    ap.add_argument("--queries", default="1,2,4,8")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--gather-every", type=int, default=4, help="candidate rows: one in this many, at random")
    ap.add_argument("--out", default=str(RESULTS / "bf16_products.json"))
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    block = torch.randn(args.rows, args.dim).to(torch.bfloat16)
    out = {"cpu": cpu_name(), "torch": torch.__version__, "rows": args.rows, "dim": args.dim,
           "cpu_bf16_instructions": list(bf16_instructions()),
           "capability": torch.backends.cpu.get_cpu_capability(), "scan_kernel_lanes": scan_kernel.simd_lanes(),
           "runs": []}
    kernel = scan_kernel.available()
    for m in (int(v) for v in args.queries.split(",")):
        Qf = torch.randn(m, args.dim)
        Q = Qf.to(torch.bfloat16)
        Qt = Q.T.contiguous()
        Qn = Qf.numpy()
        ms = median_ms({"mv_each_ms": lambda Q=Q: [torch.mv(block, q) for q in Q],
                        "queries_as_columns_ms": lambda Qt=Qt: block @ Qt,
                        "queries_as_rows_ms": lambda Q=Q: Q @ block.T,
                        "widened_float32_ms": lambda Qn=Qn: _torch_widened_products(block, Qn),
                        **({"scan_kernel_ms": lambda Qn=Qn: scan_kernel.products(block, Qn)} if kernel else {})},
                       args.repeats)
        row = {"queries": m, **ms}
        row["columns_over_rows"] = row["queries_as_columns_ms"] / row["queries_as_rows_ms"]
        best_bf16 = min(row["mv_each_ms"], row["queries_as_columns_ms"], row["queries_as_rows_ms"])
        best_torch = min(best_bf16, row["widened_float32_ms"])
        row["best_bf16_over_widened"] = best_bf16 / row["widened_float32_ms"]
        if kernel:
            row["best_torch_over_kernel"] = best_torch / row["scan_kernel_ms"]
        out["runs"].append(row)
        print(f"{m} queries: bfloat16 mv each {row['mv_each_ms']:.2f} ms, as columns {row['queries_as_columns_ms']:.2f}, "
              f"as rows {row['queries_as_rows_ms']:.2f}; widened to float32 {row['widened_float32_ms']:.2f}"
              + (f"; scan kernel {row['scan_kernel_ms']:.2f}" if kernel else "")
              + f" (columns / rows {row['columns_over_rows']:.2f}, best bfloat16 / widened "
              f"{row['best_bf16_over_widened']:.2f}"
              + (f", best torch / kernel {row['best_torch_over_kernel']:.2f})" if kernel else ")"), flush=True)
    rows = np.sort(np.random.default_rng(0).choice(args.rows, args.rows // args.gather_every, replace=False))
    qn = torch.randn(1, args.dim).numpy()
    ms = median_ms({"gather_mv_ms": lambda: _gathered_mv(block, qn[0], rows, IvfIndex.gather_rows),
                    **({"scan_kernel_indexed_ms": lambda: scan_kernel.products(block, qn, rows)} if kernel else {})},
                   args.repeats)
    out["gathered"] = {"rows": len(rows), **ms}
    print(f"1 query, {len(rows)} scattered rows: gathered + bfloat16 mv {ms['gather_mv_ms']:.2f} ms"
          + (f", scan kernel in place {ms['scan_kernel_indexed_ms']:.2f}" if kernel else ""), flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    print(f"-> {args.out} ({out['cpu']}, bfloat16 instructions: {out['cpu_bf16_instructions'] or 'none'}, scan "
          f"kernel: {str(out['scan_kernel_lanes']) + ' lanes' if kernel else 'none'})")
    return out


if __name__ == "__main__":
    main()
