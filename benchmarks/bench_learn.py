"""Learned support terrain (doc 000): training throughput and inference speed.

Prints, each with its baseline measured in the same run:

* training throughput (keyframes / s) of ``r`` and ``r+kkt`` at batch 8 on whole 256 x 256 maps of
  ``sample_data/indoor_obstacles`` (target: the KKT-loss costs no more than the network's own
  backward pass; both measured on the same batch);
* inference per keyframe (256 x 256, target <= 30 ms) against the ``li`` baseline (linear
  interpolation of the same input maps);
* a whole 2-minute run (1,200 frames, 120 keyframes of 256 x 256) predicted through the inference
  job path (target < 10 s).

The network is the shipped ``models/<name>`` checkpoint when given (``--model``), else an
untrained network of the same architecture (speed does not depend on the weights).

    python benchmarks/bench_learn.py [--model models/rigid_r_kkt] [--threads 2] [--steps 6]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]


def _timeit(fn, n: int) -> list[float]:
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=None, help="a checkpoint folder (default: an untrained rigid network)")
    ap.add_argument("--session", type=Path, default=REPO / "sample_data" / "indoor_obstacles")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", type=int, default=6, help="timed training steps per method")
    ap.add_argument("--batch", type=int, default=8)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from terrainstudio.core.gapfill import fill_linear
    from terrainstudio.learn.checkpoint import load_checkpoint
    from terrainstudio.learn.support.dataset import SupportDataset, collate_support
    from terrainstudio.learn.support.losses import LossWeights, kkt_consistency_loss, method_loss, reconstruction_loss
    from terrainstudio.learn.support.networks import RigidTerrainNet
    from terrainstudio.sessions import SessionReader

    if args.model is not None:
        net, card = load_checkpoint(args.model, map_location="cpu")
        label = f"{args.model.name} ({card.method})"
    else:
        net, card, label = RigidTerrainNet(2, width=16), None, "untrained RigidTerrainNet(width=16)"
    n_params = sum(p.numel() for p in net.parameters())
    reader = SessionReader(args.session)
    robot = reader.robot()
    ds = SupportDataset([args.session], crop=None, augment=False, features=bool(card and card.input_channels[2:]))
    K = len(ds)
    batch = collate_support([ds[i % K] for i in range(args.batch)])
    print(f"network: {label}, {n_params / 1e3:.0f}k parameters; {args.threads} threads; batch {args.batch} x 256 x 256 "
          f"from {args.session.name} ({K} keyframes)")

    # ---- training throughput
    w = LossWeights()
    net.train()
    opt = torch.optim.Adam(net.parameters(), lr=1e-4)
    res = {}
    for method in ("r", "r+kkt"):
        def step():
            opt.zero_grad(set_to_none=True)
            loss, _ = method_loss(method, False, net, batch, robot, w, threads=args.threads)
            loss.backward()
            opt.step()
        step()  # warm-up
        t = statistics.median(_timeit(step, args.steps))
        res[method] = t
        print(f"train {method:6s}: {args.batch / t:6.1f} keyframes/s ({t * 1e3:.0f} ms / step)")
    # the parts of one r+kkt step, on the same batch: the network's forward + backward of L_r alone,
    # and the KKT-loss forward + backward w.r.t. the predicted maps alone (a detached leaf)
    def net_part():
        net.zero_grad(set_to_none=True)
        reconstruction_loss(net(batch["input"]), batch["target"]).backward()

    with torch.no_grad():
        pred0 = net(batch["input"])

    def kkt_part():
        h = pred0.clone().requires_grad_(True)
        loss, _ = kkt_consistency_loss(h, batch, robot, threads=args.threads)
        loss.backward()

    net_part(), kkt_part()
    t_net = statistics.median(_timeit(net_part, args.steps))
    t_kkt = statistics.median(_timeit(kkt_part, args.steps))
    n_poses = int(batch["pose_mask"].sum())
    print(f"  network forward + backward: {t_net * 1e3:.0f} ms; KKT-loss forward + backward ({n_poses} poses): "
          f"{t_kkt * 1e3:.1f} ms = {t_kkt / t_net:.3f} x the network's (target <= 1: {'met' if t_kkt <= t_net else 'missed'}); "
          f"r+kkt / r step time {res['r+kkt'] / res['r']:.2f}x")

    # ---- inference per keyframe vs li on the same maps
    net.eval()
    xs = [torch.from_numpy(ds[i]["input"][None]) for i in range(K)]
    with torch.inference_mode():  # as predict_support_maps (the app's path) runs it
        net(xs[0])
        t_plain = statistics.median(_timeit(lambda: [net(x) for x in xs], 3)) / K
        net = net.to(memory_format=torch.channels_last)
        xcl = [x.contiguous(memory_format=torch.channels_last) for x in xs]
        net(xcl[0])
        t_inf = statistics.median(_timeit(lambda: [net(x) for x in xcl], 3)) / K
    maps = [reader.input_heightmap(i).elevation for i in range(K)]
    t_li = statistics.median(_timeit(lambda: [fill_linear(m) for m in maps], 3)) / K
    print(f"inference: {t_inf * 1e3:.1f} ms / keyframe, channels-last (target <= 30 ms: {'met' if t_inf <= 0.030 else 'missed'}); "
          f"{t_plain * 1e3:.1f} ms in the default memory layout ({t_plain / t_inf:.2f}x); "
          f"li {t_li * 1e3:.1f} ms / keyframe in the same run ({t_li / t_inf:.2f}x the network's time)")

    # ---- a 2-minute run through the inference job path (session reading, input channels, cache writes)
    from terrainstudio.infer.jobs import resolve_indices, run_inference
    from terrainstudio.infer.registry import InferenceMethod, register_method, unregister_method
    from terrainstudio.learn.support.evaluate import predict_support_maps
    from terrainstudio.testing.synthetic import make_synthetic_session

    tmp = Path(tempfile.mkdtemp())
    t0 = time.perf_counter()
    s = make_synthetic_session(tmp, "two_minutes", n_frames=1200, n_keyframes=120, grid_shape=(256, 256),
                               with_camera=False, with_lidar=False)
    print(f"  (a 1,200-frame synthetic run with 120 keyframes of 256 x 256 written in {time.perf_counter() - t0:.1f} s)")
    run_reader = SessionReader(s)
    from types import SimpleNamespace

    the_card = card or SimpleNamespace(input_channels=["height", "known"], name=label)

    def run(ctx):
        out = []
        for a in range(0, len(ctx.indices), 4):
            ctx.check_cancelled()
            out.append(predict_support_maps(net, the_card, ctx.reader, ctx.indices[a:a + 4]))
        return np.concatenate(out)

    m = register_method(InferenceMethod(name="bench_model", version=str(time.time_ns()), kind="map", title="bench", run_keyframes=run), replace=True)
    try:
        idx = resolve_indices(run_reader, m, "all")
        t0 = time.perf_counter()
        run_inference(run_reader, m, {}, idx)
        t_run = time.perf_counter() - t0
        t0 = time.perf_counter()
        li = __import__("terrainstudio.infer.registry", fromlist=["get_method"]).get_method("li")
        run_inference(run_reader, li, li.resolve_params(None), resolve_indices(run_reader, li, "all"))
        t_li_run = time.perf_counter() - t0
    finally:
        unregister_method("bench_model")
    print(f"2-minute run ({len(idx)} keyframes) predicted in {t_run:.2f} s (target < 10 s: {'met' if t_run < 10 else 'missed'}); "
          f"li on the same run {t_li_run:.2f} s ({t_run / t_li_run:.2f}x)")


if __name__ == "__main__":
    main()
