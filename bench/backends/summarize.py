#!/usr/bin/env python3
"""Summarize results/run*.jsonl into a markdown table.

For each (backend, variant, case, threads) and each run, the attempt with the
lowest foreign_cpu (CPU used by other processes during the timed windows) is
kept. The table shows the per-run values and a range when runs differ by >10%.
"""
import glob
import json
import sys
from collections import defaultdict

files = sorted(glob.glob(sys.argv[1] if len(sys.argv) > 1 else "results/run*.jsonl"))
best = defaultdict(dict)  # key -> run -> record
for f in files:
    for line in open(f):
        line = line.strip()
        if not line.startswith("{"):
            continue
        r = json.loads(line)
        k = (r["backend"], r["variant"], r["case"], r["threads"])
        cur = best[k].get(f)
        if cur is None or r["foreign_cpu"] < cur["foreign_cpu"]:
            best[k][f] = r

print("| backend | variant | case | threads | value | unit | per run | cpu/wall | foreign cpu |")
print("|---|---|---|---|---|---|---|---|---|")
order = {"burn": 0, "candle": 1, "matrixmultiply": 2, "gemm": 3}
for k in sorted(best, key=lambda k: (k[2], order.get(k[0], 9), k[1], k[3])):
    runs = [best[k][f] for f in files if f in best[k]]
    clean = [r for r in runs if r["foreign_cpu"] <= 0.25]
    note = ""
    if clean and len(clean) < len(runs):
        note = f" ({len(runs) - len(clean)} noisy run(s) dropped)"
        runs = clean
    elif not clean:
        note = " (all runs noisy)"
    vals = [r["value"] for r in runs]
    lo, hi = min(vals), max(vals)
    med = sorted(vals)[len(vals) // 2]
    if lo > 0 and hi / lo > 1.10:
        shown = f"{lo:.0f}–{hi:.0f}"
    else:
        shown = f"{med:.0f}"
    unit = runs[0]["unit"]
    per = " / ".join(f"{v:.0f}" for v in vals)
    cpu = " / ".join(f"{r['cpu_per_wall']:.2f}" for r in runs)
    foreign = " / ".join(f"{r['foreign_cpu']:.2f}" for r in runs)
    print(f"| {k[0]} | {k[1]} | {k[2]} | {k[3]} | **{shown}** | {unit} | {per} | {cpu} | {foreign}{note} |")
