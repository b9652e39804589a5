#!/usr/bin/env python3
"""Each knockout folder below DIR (default .): All and per-set R@1 of the run and of its knockout, and the two blocks' norms."""
import glob, json, os, sys
def load(p):
    return {r["set"]: r["recall"]["1"] for r in map(json.loads, open(p))}
for d in sorted(glob.glob(os.path.join(sys.argv[1] if len(sys.argv) > 1 else ".", "*/"))):
    n = os.path.basename(d.rstrip("/"))
    if not os.path.exists(d + "eval-ko.jsonl") or os.path.getsize(d + "eval-ko.jsonl") == 0:
        continue
    o, k = load(d + "eval-orig.jsonl"), load(d + "eval-ko.jsonl")
    norms = open(d + "norms.txt").read().split(": ")[-1].strip()
    per = " ".join(f"{s} {o[s]:.1f}->{k[s]:.1f}" for s in o if s != "All")
    print(f"{n}: All {o['All']:.1f} -> {k['All']:.1f} ({k['All']-o['All']:+.1f}); {per}; {norms}")
