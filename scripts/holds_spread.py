"""Seed-to-seed spread and margins of doc 004 Table II (``holds_chain`` with ``HOLDS_SPREAD_SEEDS``).

    python scripts/holds_spread.py EVAL.json [--write-card MODELS_DIR]

EVAL.json: ``terrainstudio evaluate holds ... --json`` of the shipped models (``holds_<method>``,
training seed 0) and of the same methods at other training seeds (``holds_<method>_s<seed>``), all on
the same held-out runs. Prints Table II of the shipped models (``format_text``), then per method the
mean [min, max] of F1 and balanced error over the seeds, and for each (baseline, class, metric) of
the 8 pairs (no angle, I only, D only, SVM x foot, hand) the margin of the CNN (difference of the
means), the worst case (the CNN's worst seed against the baseline's best), the spread (the larger
of the two seed ranges) and whether the margin exceeds the spread. A method with one model (the
deterministic SVM) has range 0. ``--write-card DIR``: stores the spread and the pairs in the cards of
the shipped models found in DIR (``metrics.seed_spread``).
"""

from __future__ import annotations

import json
import re
import sys

import numpy as np

from terrainstudio.learn.holds.evaluate import format_text

BASELINES = ("no_angle", "i_only", "d_only", "svm")


def spread_table(res: dict) -> dict:
    """{method: {class: {metric: [values over seeds]}}} and the pair margins."""
    vals: dict = {}
    for m in res["models"]:
        name = m["name"]
        g = re.fullmatch(r"holds_(.+?)(?:_s(\d+))?", name)
        method = m["method"]
        for c in ("foot", "hand"):
            for k in ("f1", "balanced_error"):
                vals.setdefault(method, {}).setdefault(c, {}).setdefault(k, []).append(float(res["table_ii"][name][c][k]))
        assert g, name
    pairs = []
    for b in BASELINES:
        if b not in vals or "cnn" not in vals:
            continue
        for c in ("foot", "hand"):
            for k, sign in (("f1", 1.0), ("balanced_error", -1.0)):
                ours, other = np.array(vals["cnn"][c][k]), np.array(vals[b][c][k])
                margin = sign * (ours.mean() - other.mean())
                worst = (ours.min() - other.max()) if sign > 0 else (other.min() - ours.max())
                spread = max(np.ptp(ours), np.ptp(other))
                pairs.append({"baseline": b, "class": c, "metric": k, "margin": float(margin), "worst": float(worst),
                              "spread": float(spread), "beyond_spread": bool(margin > spread)})
    return {"values": vals, "pairs": pairs}


def write_cards(t: dict, res: dict, models_dir: str) -> None:
    from pathlib import Path

    from terrainstudio.learn.checkpoint import read_card, write_card
    from terrainstudio.learn.holds.evaluate import json_safe

    seeds = sorted({int(g.group(1)) for m in res["models"] if (g := re.search(r"_s(\d+)$", m["name"]))})
    for m in res["models"]:
        d = Path(models_dir) / m["name"]
        if re.search(r"_s\d+$", m["name"]) or not (d / "card.json").is_file():
            continue
        card = read_card(d)
        card.metrics["seed_spread"] = json_safe({"training_seeds": [0] + seeds, "values": t["values"],
                                                 "pairs": t["pairs"], "sessions": res.get("data")})
        write_card(d, card)
        print(f"wrote the seed spread into {d / 'card.json'}")


def main(path: str, models_dir: str | None = None) -> None:
    res = json.load(open(path))
    shipped = dict(res, models=[m for m in res["models"] if not re.search(r"_s\d+$", m["name"])])
    print(format_text(shipped))
    t = spread_table(res)
    print("\nSeed-to-seed spread (mean [min, max] over the training seeds, same held-out runs):")
    for method, v in t["values"].items():
        n = len(v["foot"]["f1"])
        cells = [f"{np.mean(v[c][k]):.3f} [{np.min(v[c][k]):.3f}, {np.max(v[c][k]):.3f}]"
                 for c in ("foot", "hand") for k in ("f1", "balanced_error")]
        print(f"  {method:<9} ({n} seeds) foot F1 {cells[0]}  foot BER {cells[1]}  hand F1 {cells[2]}  hand BER {cells[3]}")
    print("\nCNN vs baseline (margin = difference of the means, positive = CNN better; worst = CNN's worst seed vs "
          "the baseline's best; spread = the larger seed range):")
    for p in t["pairs"]:
        print(f"  {p['baseline']:<9} {p['class']:<5} {p['metric']:<15} margin {p['margin']:+.3f}  worst {p['worst']:+.3f}  "
              f"spread {p['spread']:.3f}  {'beyond the spread' if p['beyond_spread'] else 'NOT beyond the spread'}")
    n = sum(p["beyond_spread"] for p in t["pairs"])
    print(f"\n{n} of {len(t['pairs'])} (baseline, class, metric) comparisons beyond the spread")
    if models_dir:
        write_cards(t, res, models_dir)


if __name__ == "__main__":
    args = sys.argv[1:]
    out = None
    if "--write-card" in args:
        i = args.index("--write-card")
        out = args[i + 1]
        del args[i:i + 2]
    main(args[0], out)
