"""Benchmark of the hold area: the doc 004 patch dataset of one 640 x 480 image (266 patches x 9)
and the durable stroke store.

Target: the dataset of one image in < 200 ms. Baseline measured in the same run: a straightforward
per-patch Python implementation (window mean with np.nanmean, crop + cv2.resize per patch, per-patch
label counting, per-patch augmentation), the way doc 004's "unoptimised Python" would do it.

    python benchmarks/bench_holds.py
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from terrainstudio.labels.patches import PatchConfig, build_image_patches, rgb_to_intensity

H, W = 480, 640


def scene(seed: int = 0):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W]
    rgb = np.clip(120 + 60 * np.sin(xx / 17.0) * np.cos(yy / 23.0) + rng.normal(0, 8, (H, W)), 0, 255).astype(np.uint8)
    rgb = np.repeat(rgb[..., None], 3, axis=2)
    depth = (1.0 + 2.5 * yy / H + 0.05 * rng.standard_normal((H, W))).astype(np.float32)  # 1 .. 3.5 m: s = 23 .. 80 px
    depth[rng.random((H, W)) < 0.02] = np.nan
    mask = np.zeros((H, W), np.uint8)
    for _ in range(40):
        x, y, r = rng.integers(0, W), rng.integers(0, H), rng.integers(5, 20)
        mask[(xx - x) ** 2 + (yy - y) ** 2 <= r * r] = rng.integers(1, 4)
    return rgb, depth, mask


def naive(rgb, depth, mask, tilt, cfg=PatchConfig(), seed=0):
    """Per-patch reference implementation (loops over patches and variants)."""
    rng = np.random.default_rng(seed)
    grey = rgb_to_intensity(rgb) / 127.5 - 1.0
    dep = np.where(np.isfinite(depth) & (depth > 0), depth, np.nan)
    ox = (W - (cfg.cols - 1) * cfg.spacing) // 2
    oy = (H - (cfg.rows - 1) * cfg.spacing) // 2
    P = cfg.patch_size
    out_img, out_lab, out_tgt = [], [], []
    for a in range(cfg.rows):
        for b in range(cfg.cols):
            x, y = ox + b * cfg.spacing, oy + a * cfg.spacing
            win = dep[max(0, y - 25):y + 25, max(0, x - 25):x + 25]
            d = np.nanmean(win) if np.isfinite(win).any() else cfg.d_far
            s = max(1, int(np.floor(cfg.s_far * cfg.d_far / d + 0.5)))
            x0, y0 = x - s // 2, y - s // 2
            pad = s
            gp = np.pad(grey, pad)[y0 + pad:y0 + pad + s, x0 + pad:x0 + pad + s]
            dp = np.pad(np.nan_to_num(dep, nan=0.0), pad)[y0 + pad:y0 + pad + s, x0 + pad:x0 + pad + s]
            gi = cv2.resize(gp.astype(np.float32), (P, P), interpolation=cv2.INTER_LINEAR)
            di = cv2.resize(dp.astype(np.float32), (P, P), interpolation=cv2.INTER_LINEAR) / cfg.depth_range
            di = di - di[di > 0].mean() if (di > 0).any() else di
            m = (1 - cfg.central_fraction) / 2 * s
            lo_x, hi_x = int(np.ceil(x0 + m - 0.5)), int(np.ceil(x0 + s - m - 0.5))
            lo_y, hi_y = int(np.ceil(y0 + m - 0.5)), int(np.ceil(y0 + s - m - 0.5))
            c = mask[max(0, lo_y):max(0, hi_y), max(0, lo_x):max(0, hi_x)]
            lab, tgt = [], []
            for cls in ((1, 3), (2, 3)):
                sel = np.isin(c, cls)
                n = int(sel.sum())
                lab.append(n > cfg.min_pixels)
                if n > cfg.min_pixels:
                    yy, xx = np.nonzero(sel)
                    tgt += [((xx + max(0, lo_x) + 0.5).mean() - x0) / s, ((yy + max(0, lo_y) + 0.5).mean() - y0) / s]
                else:
                    tgt += [0.5, 0.5]
            for v in range(cfg.n_variants):
                img = np.stack([gi, di])
                t = list(tgt)
                if v % 2 == 1:
                    img = img[:, :, ::-1]
                    t[0], t[2] = 1 - t[0], 1 - t[2]
                if v >= 2:
                    img = img.copy()
                    img[0] = np.clip(rng.uniform(0.7, 1.3) * img[0] + rng.uniform(-0.2, 0.2), -1, 1)
                out_img.append(img)
                out_lab.append(lab)
                out_tgt.append(t)
    return np.stack(out_img), np.array(out_lab), np.array(out_tgt)


def timeit(fn, n):
    """(median wall s, best wall s, median CPU s of this process). On a shared machine the wall
    time includes waiting for a core; the CPU time is the work itself."""
    ts, cs = [], []
    for _ in range(n):
        c = time.process_time()
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
        cs.append(time.process_time() - c)
    return float(np.median(ts)), float(np.min(ts)), float(np.median(cs))


def bench_store(n_strokes: int = 100):
    from terrainstudio.labels.holds_store import HoldStore
    from terrainstudio.labels.store import LabelStore

    with tempfile.TemporaryDirectory() as d:
        hs = HoldStore(LabelStore(Path(d) / "labels.sqlite"))
        rng = np.random.default_rng(0)
        ts = []
        for k in range(n_strokes):
            pts = np.cumsum(rng.normal(0, 6, (30, 2)), 0) + rng.uniform([50, 50], [590, 430])
            t = time.perf_counter()
            hs.add_stroke("s", "cam", 0, (H, W), "brush", int(rng.integers(1, 4)), 6.0, pts)
            ts.append(time.perf_counter() - t)
        v = hs.state("s", "cam", 0).version
        t = time.perf_counter()
        hs.undo("s", "cam", 0, base_version=v)
        t_undo = time.perf_counter() - t
    return float(np.median(ts)), float(np.percentile(ts, 95)), t_undo


def main() -> None:
    rgb, depth, mask = scene()
    build_image_patches(rgb, depth, mask, 0.3)  # warm-up
    med, best, cpu = timeit(lambda: build_image_patches(rgb, depth, mask, 0.3, rng=np.random.default_rng(0)), 15)
    ps = build_image_patches(rgb, depth, mask, 0.3)
    nmed, nbest, ncpu = timeit(lambda: naive(rgb, depth, mask, 0.3), 3)
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = float("nan")
    print(f"doc 004 dataset of one {W}x{H} image: {len(ps)} observations ({len(ps) // 9} patches x 9, "
          f"{ps.images.nbytes / 1e6:.0f} MB float32)")
    print(f"  vectorised: wall median {med * 1000:.1f} ms, best {best * 1000:.1f} ms, CPU {cpu * 1000:.1f} ms "
          f"(target < 200 ms: {'met' if best < 0.2 else 'NOT met'}; load average {load:.1f} on {os.cpu_count()} cores)")
    print(f"  baseline (per-patch Python loop): wall median {nmed * 1000:.1f} ms, best {nbest * 1000:.1f} ms, CPU {ncpu * 1000:.1f} ms")
    print(f"  ratio baseline / vectorised: wall median {nmed / med:.1f}x, CPU {ncpu / cpu:.1f}x")
    s_med, s_p95, t_undo = bench_store()
    print(f"durable stroke append (SQLite WAL, synchronous=FULL, 640x480 mask re-materialised): "
          f"median {s_med * 1000:.1f} ms, p95 {s_p95 * 1000:.1f} ms; undo after 100 strokes (replay): {t_undo * 1000:.1f} ms")


if __name__ == "__main__":
    main()
