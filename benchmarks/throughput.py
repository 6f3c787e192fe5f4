"""Throughput benchmark: runs ``tdmpc2 bench`` for model sizes and compute settings in one process each, and prints
a Markdown table (ms per planning call and per update, GFLOP per call, achieved GFLOP/s and its fraction of the
measured matmul peak, estimated agent steps/s, peak memory).

    python benchmarks/throughput.py --sizes 1 5 --settings "compile=false dtype=float32" "" --repeats 7
    python benchmarks/throughput.py --sizes 1 --settings "num_envs=4" --loop-steps 4000

A setting is extra ``key=value`` arguments; "" is the default (compile/dtype ``auto``: the fast path on a CPU). The
table shows the compile/dtype each run resolved to.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--task", default="cartpole-swingup")
    p.add_argument("--sizes", nargs="+", type=int, default=[1, 5])
    p.add_argument("--settings", nargs="+", default=["compile=false dtype=float32", ""])
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--loop-steps", type=int, default=0,
                   help="also time the real training loop (needs two episodes after the first: 1000 for cartpole)")
    args = p.parse_args()
    print("| model_size | setting | plan ms | update ms | plan GFLOP | update GFLOP | plan GFLOP/s (% of peak) "
          "| update GFLOP/s | est. agent steps/s | loop agent steps/s | peak RSS MB |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for size in args.sizes:
        for setting in args.settings:
            cmd = [sys.executable, "-m", "tdmpc2", "bench", f"task={args.task}", f"model_size={size}",
                   f"repeats={args.repeats}", f"loop_steps={args.loop_steps}", *setting.split()]
            r = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
            loop = f"{r['loop_agent_steps_per_s']:.2f}" if r.get("loop_agent_steps_per_s") else "-"
            peak = r["matmul_peak_gflops"][r["dtype"]]
            fused = ", fused kernels" if r.get("fused_kernels") else ""
            label = f"{setting or 'default'} ({'compile' if r['compile'] else 'eager'} {r['dtype']}{fused})"
            print(f"| {size} | {label} | {r['plan_ms']:.0f} | {r['update_ms']:.0f} | "
                  f"{r['plan_gflop']:.1f} | {r['update_gflop']:.1f} | {r['plan_gflops_per_s']:.0f} "
                  f"({100 * r['plan_gflops_per_s'] / peak:.0f}%) | {r['update_gflops_per_s']:.0f} | "
                  f"{r['est_agent_steps_per_s']:.2f} | {loop} | {r['peak_rss_mb']:.0f} |", flush=True)


if __name__ == "__main__":
    main()
