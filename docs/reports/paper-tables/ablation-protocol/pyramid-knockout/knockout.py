#!/usr/bin/env python3
"""Copy a tdfa run's checkpoint (`latest`, or the name given) with the pyramid's
way into level 0 cut.

In TDFANet-DPR-FA-TSP(-DA) the coarser levels reach the descriptor only
through the level-0 query projection, Q_0 = W_F F_{t,0} + Upsample(W_A A_1) + b
(eq. 7). Zeroing W_A (the columns after the first C_0) leaves the trained
level-0 layer, its attention (if any) and the head as they are, without the
pyramid. Prints the two blocks' Frobenius norms. Usage:
    knockout.py RUN_DIR OUT_DIR [CHECKPOINT]
"""
import json, math, os, struct, sys

FNV_OFFSET, FNV_PRIME, MASK = 0xCBF29CE484222325, 0x100000001B3, (1 << 64) - 1

def fnv1a64(data):
    h = FNV_OFFSET
    for b in data:
        h = ((h ^ b) * FNV_PRIME) & MASK
    return h

run, out = sys.argv[1], sys.argv[2]
name = sys.argv[3] if len(sys.argv) > 3 else "latest"
side = json.load(open(os.path.join(run, name + ".json")))
raw = bytearray(open(os.path.join(run, side["weights_file"]), "rb").read())
n = struct.unpack("<Q", raw[:8])[0]
header = json.loads(raw[8:8 + n])
var = "stpdfa.dfa0.query_proj.weight"
t = header[var]
assert t["dtype"] == "F32", t
rows, cols = t["shape"]
c0 = rows  # W_F is the first C_0 columns (the identity at the start)
start = 8 + n + t["data_offsets"][0]
vals = list(struct.unpack(f"<{rows * cols}f", raw[start:start + 4 * rows * cols]))
norm = lambda xs: math.sqrt(sum(x * x for x in xs))
wf = [vals[r * cols + c] for r in range(rows) for c in range(c0)]
wa = [vals[r * cols + c] for r in range(rows) for c in range(c0, cols)]
print(f"{run} {name}: {var} [{rows}, {cols}]: |W_F| {norm(wf):.4f}, |W_A| {norm(wa):.4f}")
for r in range(rows):
    for c in range(c0, cols):
        vals[r * cols + c] = 0.0
raw[start:start + 4 * rows * cols] = struct.pack(f"<{rows * cols}f", *vals)
os.makedirs(out, exist_ok=True)
open(os.path.join(out, side["weights_file"]), "wb").write(raw)
side["weights_fnv1a64"] = f"{fnv1a64(raw):016x}"
side["weights_bytes"] = len(raw)
json.dump(side, open(os.path.join(out, name + ".json"), "w"), indent=2)
