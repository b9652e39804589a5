"""The aggregator of tdfa-stpdfa in PyTorch, for side-by-side timing.

The same layers as crates/tdfa-stpdfa (pyramid of three BasicBlocks, four
DFA layers from level 3 to 0 with single-scale deformable attention, the
1x1 MLP + GeM + L2 head), with Deformable DETR's pure-PyTorch sampling
(grid_sample) in place of its CUDA kernel. Inference: eval mode, no_grad,
freshly initialised weights, a window of K = 3 maps of ReLU'd uniform
noise. Prints one JSON line per preset with medians in milliseconds.

    python3 bench/pytorch/stpdfa.py [--threads 2] [--runs 7]
"""

import argparse
import json
import math
import statistics
import time

import torch
import torch.nn as nn
import torch.nn.functional as F


class Block(nn.Module):
    def __init__(self, cin, cout):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, 2, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.shortcut = nn.Conv2d(cin, cout, 1, 2, 0, bias=False)
        self.bn_shortcut = nn.BatchNorm2d(cout)

    def forward(self, x):
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return F.relu(y + self.bn_shortcut(self.shortcut(x)))


class DeformAttn(nn.Module):
    def __init__(self, c, heads, points):
        super().__init__()
        self.h, self.p = heads, points
        self.value_proj = nn.Linear(c, c)
        self.offsets = nn.Linear(c, heads * points * 2)
        self.weights = nn.Linear(c, heads * points)
        self.output_proj = nn.Linear(c, c)

    def forward(self, q, src, hh, ww, ref):
        b, n, c = q.shape
        dh = c // self.h
        value = self.value_proj(src).view(b, n, self.h, dh).permute(0, 2, 3, 1)
        value = value.reshape(b * self.h, dh, hh, ww)
        loc = self.offsets(q).view(b, n, self.h, self.p, 2) + ref
        # (row, col) in cells to grid_sample's (x, y) in [-1, 1].
        grid = torch.stack(
            [(loc[..., 1] + 0.5) / ww * 2 - 1, (loc[..., 0] + 0.5) / hh * 2 - 1], -1
        )
        grid = grid.permute(0, 2, 1, 3, 4).reshape(b * self.h, n, self.p, 2)
        s = F.grid_sample(value, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        w = self.weights(q).view(b, n, self.h, self.p).softmax(-1)
        w = w.permute(0, 2, 1, 3).reshape(b * self.h, 1, n, self.p)
        out = (s * w).sum(-1).view(b, self.h, dh, n).permute(0, 3, 1, 2).reshape(b, n, c)
        return self.output_proj(out)


class Dfa(nn.Module):
    def __init__(self, c, coarser, heads, points):
        super().__init__()
        self.query_proj = nn.Linear(c + coarser, c) if coarser else None
        self.advanced_proj = nn.Linear(2 * c, c)
        self.attn = DeformAttn(c, heads, points)
        self.norm1 = nn.LayerNorm(c)
        self.ffn1 = nn.Linear(c, 4 * c)
        self.ffn2 = nn.Linear(4 * c, c)
        self.norm2 = nn.LayerNorm(c)
        self.drop = nn.Dropout(0.1)

    def forward(self, cur, older, coarse, hh, ww):
        q = self.query_proj(torch.cat([cur, coarse], -1)) if self.query_proj else cur
        ys, xs = torch.meshgrid(torch.arange(hh), torch.arange(ww), indexing="ij")
        ref = torch.stack([ys, xs], -1).reshape(1, hh * ww, 1, 1, 2).float()
        m = sum(self.attn(self.advanced_proj(torch.cat([q, f], -1)), f, hh, ww, ref) for f in older)
        x = self.norm1(self.drop(m) + q)
        return self.norm2(x + self.drop(self.ffn2(self.drop(F.relu(self.ffn1(x))))))


class Head(nn.Module):
    def __init__(self, c, d=256):
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(c, d), nn.Linear(d, d)
        self.p = nn.Parameter(torch.ones(1) * 3.0)

    def forward(self, tokens):
        x = self.fc2(F.relu(self.fc1(tokens))).clamp(min=1e-6)
        g = x.pow(self.p).mean(1).pow(1.0 / self.p)
        return F.normalize(g, dim=-1)


class Stpdfa(nn.Module):
    def __init__(self, c, heads, points=4):
        super().__init__()
        self.stages = nn.ModuleList([Block(c << l, c << (l + 1)) for l in range(3)])
        self.layers = nn.ModuleList(
            [Dfa(c << l, (c << (l + 1)) if l < 3 else 0, heads, points) for l in (3, 2, 1, 0)]
        )
        self.head = Head(c)

    def pyramid(self, x):
        levels = [x]
        for s in self.stages:
            levels.append(s(levels[-1]))
        return levels

    def forward(self, frames):
        k, b = len(frames), frames[0].shape[0]
        levels = self.pyramid(torch.cat(frames, 0))
        a = None
        for layer, l in zip(self.layers, (3, 2, 1, 0)):
            lv = levels[l]
            _, c, hh, ww = lv.shape
            tok = lv.flatten(2).transpose(1, 2)
            cur, older = tok[(k - 1) * b :], [tok[f * b : (f + 1) * b] for f in range(k - 1)]
            coarse = None
            if a is not None:
                ah, aw, at = a
                up = F.interpolate(at.transpose(1, 2).reshape(b, -1, ah, aw), size=(hh, ww), mode="bilinear", align_corners=False)
                coarse = up.flatten(2).transpose(1, 2)
            a = (hh, ww, layer(cur, older, coarse, hh, ww))
        return self.head(a[2])


def median_ms(fn, runs):
    fn()
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=7)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    for preset, c, heads, hh, ww in (("tiny", 16, 4, 108, 124), ("paper", 64, 8, 216, 248)):
        net = Stpdfa(c, heads).eval()
        frames = [torch.relu(torch.rand(1, c, hh, ww) * 3 - 2) for _ in range(3)]
        with torch.no_grad():
            full = median_ms(lambda: net(frames), args.runs)
            batch = torch.cat(frames, 0)
            pyr = median_ms(lambda: net.pyramid(batch), args.runs)
            tokens = frames[2].flatten(2).transpose(1, 2).contiguous()
            head = median_ms(lambda: net.head(tokens), args.runs)
        print(json.dumps({
            "preset": preset, "torch": torch.__version__, "threads": args.threads,
            "forward_k3_ms": round(full, 1), "pyramid_k3_ms": round(pyr, 1), "head_ms": round(head, 1),
        }))


if __name__ == "__main__":
    main()
