"""Benchmark of the doc 004 hold models (issue 15): hold prediction on one 640 x 480 image (266
patches: region proposal + network), the sec. IV route plan, and training throughput.

Targets (issue 15): prediction under 200 ms per image on this 2-core CPU (doc 004: about 2 s on a
4-core i7), a route plan under 1 s (doc 004: 30 s). Baselines measured in the same run, on the same
image and weights: the previous path (one channels-last pass over all 266 patches under
``torch.no_grad``, the layers in their written order: ReLU before pooling) and the same network one
patch at a time (batch 1), the way an unbatched implementation runs it. The split of the time
(region proposal, patch extraction, network) is printed too, and the load average before and after
(the machine is shared). Uses the shipped ``models/holds_cnn`` when present (else an untrained
network of the same architecture) on an image of ``sample_data/climbing_wall``.

    python benchmarks/bench_holds_model.py [--threads N] [--repeat 5] [--image M]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]


def _model():
    from terrainstudio.learn.holds.predict import load_hold_model

    shipped = ROOT / "models" / "holds_cnn"
    if (shipped / "card.json").is_file():
        return (*load_hold_model(shipped), "models/holds_cnn")
    from types import SimpleNamespace

    from terrainstudio.learn.holds.networks import HoldNet

    torch.manual_seed(0)
    return HoldNet().eval(), SimpleNamespace(architecture={"name": "holds_cnn_v1"}), "untrained HoldNet"


CPU = {}


def _best(fn, repeat, key=None):
    """Best wall time of ``repeat`` calls (and, under ``key``, the CPU time of that call in CPU[key]:
    on a shared machine the wall time includes waiting for a core)."""
    ts, cs = [], []
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        ts.append(time.perf_counter() - t)
        cs.append(time.process_time() - c)
    if key:
        CPU[key] = cs[int(np.argmin(ts))]
    return min(ts), out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--image", type=int, default=5, help="image of the arm camera (5: all 266 patches see the wall; "
                    "0: 207 do, the network skips the rest)")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    from terrainstudio.labels.patches import PatchConfig, extract_patches, propose_regions, side_channels
    from terrainstudio.learn.holds.predict import predict_image
    from terrainstudio.learn.holds.route import plan_route
    from terrainstudio.sessions import SessionReader

    r = SessionReader(ROOT / "sample_data" / "climbing_wall")
    cam = "arm"
    m = a.image
    rgb, depth, tilt = r.image(cam, m), r.depth(cam, m), float(r.camera_tilt(cam)[m])
    model, card, name = _model()
    import os

    load0 = os.getloadavg()
    print(f"model: {name}; torch threads {a.threads}; image {cam}/{m}, {rgb.shape[1]} x {rgb.shape[0]}; "
          f"load average {load0[0]:.1f} / {load0[1]:.1f} / {load0[2]:.1f} on {os.cpu_count()} CPUs")
    from terrainstudio.learn.holds.predict import predict_patches

    cfg = PatchConfig()

    def previous():  # the path before: one channels-last pass of all patches, ReLU before pooling
        prop = propose_regions(depth, cfg)
        patches = extract_patches(rgb, depth, prop, cfg)
        side = np.tile(side_channels(tilt), (len(prop), 1))
        with torch.no_grad():
            x = torch.from_numpy(patches).contiguous(memory_format=torch.channels_last)[:, model.index]
            if model.input_scale is not None:  # the card's standardisation constants, one per channel
                x = x * torch.tensor(model.input_scale, dtype=x.dtype)[None, :, None, None]
            f = torch.flatten(model.features(x), 1)
            out = model.fc(torch.cat([f, torch.from_numpy(side.astype(np.float32))], 1) if model.use_side else f)
        return np.where(prop.depth_valid[:, None], 1 / (1 + np.exp(-out[:, :2].double().numpy())), 0.0)

    predict_image(model, card, rgb, depth, tilt)  # warm-up
    previous()
    t_prev, p_prev = _best(previous, a.repeat, 'prev')
    t_pred, pred = _best(lambda: predict_image(model, card, rgb, depth, tilt), a.repeat, 'pred')
    t_prop, prop = _best(lambda: propose_regions(depth, cfg), a.repeat)
    t_ext, patches = _best(lambda: extract_patches(rgb, depth, prop, cfg), a.repeat)
    side_all = np.tile(side_channels(tilt), (len(prop), 1))
    t_net, _ = _best(lambda: predict_patches(model, card, patches, side_all), a.repeat)
    print(f"prediction per image ({len(prop)} patches, {int(prop.depth_valid.sum())} with depth): {1000 * t_pred:.0f} ms (CPU {1000 * CPU['pred']:.0f} ms) = "
          f"proposal {1000 * t_prop:.1f} + patches {1000 * t_ext:.1f} + network {1000 * t_net:.0f} ms; "
          f"target < 200 ms: {'met' if t_pred < 0.2 else 'NOT met'}")
    print(f"previous path (one pass, ReLU before pooling): {1000 * t_prev:.0f} ms (CPU {1000 * CPU['prev']:.0f} ms); "
          f"ratio {t_prev / t_pred:.2f}x; largest probability difference {np.abs(pred['prob'] - p_prev).max():.1e}")

    def per_patch():
        cfg = PatchConfig()
        prop = propose_regions(depth, cfg)
        patches = extract_patches(rgb, depth, prop, cfg)
        side = torch.from_numpy(side_channels(tilt)[None])
        with torch.no_grad():
            return [model(torch.from_numpy(patches[i:i + 1]).contiguous(memory_format=torch.channels_last), side)
                    for i in range(len(prop))]

    t_base, _ = _best(per_patch, max(1, a.repeat // 2), 'base')
    print(f"one patch at a time (baseline): {1000 * t_base:.0f} ms (CPU {1000 * CPU['base']:.0f} ms); "
          f"ratio {t_base / t_pred:.1f}x")
    print(f"load average after: {os.getloadavg()[0]:.1f}")
    thr = 0.5 if (pred["prob"] >= 0.5).sum() >= 4 else float(np.sort(pred["prob"].ravel())[-40])
    t_route, route = _best(lambda: plan_route(pred, depth, np.asarray(r.camera(cam).K), tilt, threshold=thr), a.repeat, 'route')
    print(f"route plan: {1000 * t_route:.0f} ms ({route['n_holds']} holds, found {route['found']}); "
          f"CPU {1000 * CPU['route']:.0f} ms; target < 1 s: {'met' if t_route < 1.0 else 'NOT met'}")
    # training throughput: optimiser steps of batch 32 on augmented patches (eq. 1 loss)
    from terrainstudio.learn.holds.losses import multitask_loss
    from terrainstudio.learn.holds.networks import HoldNet

    torch.manual_seed(0)
    net = HoldNet().to(memory_format=torch.channels_last)  # as HoldsTask trains it
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    x, s = torch.randn(32, 2, 60, 60), torch.randn(32, 3)
    lab, tg = (torch.rand(32, 2) < 0.2).float(), torch.rand(32, 4)

    def step():
        opt.zero_grad()
        loss, _ = multitask_loss(net(x.contiguous(memory_format=torch.channels_last), s), lab, tg)
        loss.backward()
        opt.step()

    step()
    t_step, _ = _best(step, a.repeat, 'step')
    print(f"training: {32 / t_step:.0f} patches/s (batch 32, {1000 * t_step:.0f} ms per step; CPU {1000 * CPU['step']:.0f} ms)")


if __name__ == "__main__":
    main()
