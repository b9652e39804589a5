#!/usr/bin/env python3
"""Table II over seeds: All R@N from each seed's summary.json (unrounded), the
per-set R@1 from its report.md's first table. Args: seed folders."""
import json, os, sys, statistics as st
rows, order, sets = {}, [], None
for d in sys.argv[1:]:
    summary = {r["method"]: r["recall"] for r in json.load(open(os.path.join(d, "summary.json")))}
    lines = open(os.path.join(d, "report.md")).read().splitlines()
    i = next(k for k, l in enumerate(lines) if l.startswith("| method | All R@1"))
    sets = [c.strip() for c in lines[i].strip("|").split("|")][4:]
    for l in lines[i + 2:]:
        if not l.startswith("|"):
            break
        cells = [c.strip() for c in l.strip("|").split("|")]
        m = cells[0]
        if m not in rows:
            rows[m] = []
            order.append(m)
        r = summary[m]
        rows[m].append([r["1"], r["5"], r["10"]] + [float(c) for c in cells[4:]])
print("| method | All R@1 by seed | mean (spread) | All R@5 | All R@10 | " + " | ".join(sets) + " |")
for m in order:
    v = rows[m]
    r1 = [x[0] for x in v]
    cols = [st.mean(x[j] for x in v) for j in range(1, len(v[0]))]
    print(f"| {m} | {' / '.join(f'{x:.1f}' for x in r1)} | {st.mean(r1):.1f} ({max(r1)-min(r1):.1f}) | "
          + " | ".join(f"{c:.1f}" for c in cols) + " |")
print()
pairs = list(zip(order, order[1:])) + [(order[1], order[-1])]
for a, b in pairs:
    d = [y[0] - x[0] for x, y in zip(rows[a], rows[b])]
    se = st.stdev(d) / len(d) ** 0.5 if len(d) > 1 else float("nan")
    print(f"{b} - {a}: {' / '.join(f'{x:+.1f}' for x in d)}, mean {st.mean(d):+.1f}, s.e. {se:.1f}")
