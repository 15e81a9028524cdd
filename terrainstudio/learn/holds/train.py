"""Training of the doc 004 hold models: the :class:`HoldsTask` of the learn trainer (the CNN and
its Table II ablations) and :func:`fit_linear` (the sec. III-E SVM baseline, scikit-learn).

Methods (``HoldsOptions.method``): ``cnn`` (intensity + depth + the tilt side channel, "our
method"), ``no_angle`` (side channel removed), ``i_only`` (intensity only), ``d_only`` (depth only),
``svm`` (linear SVMs + linear regressions on the 22 features).

Class imbalance (issue 15 item 8): with ``class_weight=True`` the NLL of positive labels is weighted
by ``clip(negatives / positives, 1, 20)`` of the training set, per class (eq. 1 otherwise); the SVMs
use ``class_weight="balanced"``. Checkpoints are selected on ``val_f1`` (mean F1 of foot and hand at
p >= 0.5, max).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from terrainstudio.learn.trainer import BaseTrainTask

from . import networks
from .dataset import HoldImages, HoldTrainDataset, load_hold_images
from .losses import multitask_loss
from .metrics import hold_scores

__all__ = ["HoldsOptions", "HoldsTask", "input_scale", "train_holds", "fit_linear", "fit_linear_model", "load_split", "train_table_ii", "METHODS", "METHOD_TITLES", "split_images"]

METHODS = ("cnn", "no_angle", "i_only", "d_only", "svm")
METHOD_TITLES = {"cnn": "Our method", "no_angle": "No angle", "i_only": "I Only", "d_only": "D Only", "svm": "SVM"}
ROBOT = "rgbd_camera"


@dataclass
class HoldsOptions:
    """Task options of a hold model (JSON in the card's ``config.task``)."""

    method: str = "cnn"
    source: str = "truth"            # truth (simulated masks) | painted (the label store)
    class_weight: bool = True
    lam: float = 1.0                 # λ of eq. 1
    kernel: int = 3
    variants: int = 9                # x9 augmentation
    val_sessions: list[str] | None = None
    val_every: int = 5               # without val_sessions: every 5th image of each session validates
    epoch_size: int | None = 8192    # augmented items per epoch (None: all 9 x N)
    camera: str | None = None
    default_tilt: float | None = None
    svm_c: float = 0.1
    half: bool = True                # store a CNN's weights in float16
    standardize: bool = False        # scale each input channel to unit std over the training patches (off: the shipped recipe)
    dropout: float = 0.0             # dropout on the CNN's hidden fully connected layers while training (0: none)

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method: expected one of {list(METHODS)}, found {self.method!r}")
        if self.source not in ("truth", "painted"):
            raise ValueError(f"source: expected 'truth' or 'painted', found {self.source!r}")
        networks.check_dropout(self.dropout)  # before any data are read

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def architecture(self) -> dict:
        if self.method == "svm":
            return {"name": networks.LINEAR_ARCH, "kwargs": {"n_features": 22}}
        ch = {"i_only": ["intensity"], "d_only": ["depth"]}.get(self.method, ["intensity", "depth"])
        kw = {"channels": ch, "side": self.method != "no_angle", "kernel": int(self.kernel)}
        if self.dropout:  # only when used: the cards of models trained without it stay as they were
            kw["dropout"] = float(self.dropout)
        return {"name": networks.CNN_ARCH, "kwargs": kw}

    def input_channels(self) -> list[str]:
        a = self.architecture()
        if self.method == "svm":
            return ["depth", "tilt"]
        return list(a["kwargs"]["channels"]) + (["tilt"] if a["kwargs"]["side"] else [])


def load_split(sessions, o: HoldsOptions, hold_store=None, images: dict | None = None) -> tuple[HoldImages, HoldImages]:
    """(train, val) patches: ``o.val_sessions`` validate, else every ``o.val_every``-th image."""
    kw = dict(source=o.source, hold_store=hold_store, camera=o.camera, default_tilt=o.default_tilt, images=images)
    data = load_hold_images([str(p) for p in sessions], **kw)
    if o.val_sessions:
        train, val = data, load_hold_images([str(p) for p in o.val_sessions], **kw)
    else:
        tr, va = split_images(data, o.val_every)
        train, val = data.subset(tr), data.subset(va)
    if len(train) == 0:
        raise ValueError("no training patches (with depth) in the given sessions")
    return train, val


def split_images(data: HoldImages, every: int) -> tuple[np.ndarray, np.ndarray]:
    """Patch indices (train, val): image ``m`` of each session validates when ``m % every == every - 1``."""
    val_img = np.array([(i["m"] % every) == every - 1 for i in data.info], bool)
    v = val_img[data.image]
    return np.nonzero(~v)[0], np.nonzero(v)[0]


def _evaluate(model, card_like, data: HoldImages) -> dict:
    from .predict import predict_patches

    prob, coords = predict_patches(model, card_like, data.images, data.side)
    return hold_scores(prob, coords, data.labels, data.targets, data.sizes)


class HoldsTask(BaseTrainTask):
    """The doc 004 hold :class:`~terrainstudio.learn.trainer.TrainTask` (CNN methods)."""

    name = "holds"

    def __init__(self, sessions, options: HoldsOptions, seed: int = 0, hold_store=None, images: dict | None = None,
                 store_versions: dict | None = None, split: tuple[HoldImages, HoldImages] | None = None):
        if options.method == "svm":
            raise ValueError("method 'svm' is fitted by fit_linear(), not by the trainer")
        self.sessions = [str(p) for p in sessions]
        self.opts = options
        self.seed = int(seed)
        self.store_versions = store_versions or {}
        o = options
        self.train_data, self.val_data = split or load_split(self.sessions, o, hold_store, images)
        rate = np.maximum(self.train_data.labels.mean(0), 1e-6)
        w = np.clip((1 - rate) / rate, 1.0, 20.0) if o.class_weight else np.ones(2)
        self.pos_weight = torch.tensor(w, dtype=torch.float32)
        self._train = HoldTrainDataset(self.train_data, variants=o.variants, seed=self.seed, epoch_size=o.epoch_size)
        self._val = HoldTrainDataset(self.val_data, variants=1) if len(self.val_data) else None
        self._input_scale: list[float] | None = None  # architecture(): the standardisation factors

    def architecture(self) -> dict:
        a = self.opts.architecture()
        if self.opts.standardize:
            if self._input_scale is None:  # once per task (a fixed sample of the patches)
                self._input_scale = input_scale(self.train_data, a["kwargs"]["channels"])
            a["kwargs"]["input_scale"] = list(self._input_scale)
        return a

    def build_model(self):
        """The registered network in channels-last (NHWC) memory: the same weights and outputs, 1.4x
        the training throughput of NCHW on this CPU (``benchmarks/bench_holds_model.py``)."""
        return super().build_model().to(memory_format=torch.channels_last)

    def set_epoch(self, epoch: int) -> None:
        self._train.set_epoch(epoch)

    def training_step(self, model, batch, device):
        out = model(batch["image"].to(device).contiguous(memory_format=torch.channels_last), batch["side"].to(device))
        loss, m = multitask_loss(out, batch["label"].to(device), batch["target"].to(device), self.opts.lam,
                                 self.pos_weight.to(device))
        return loss, m

    @torch.no_grad()
    def validate(self, model, dataset, device) -> dict:
        d = dataset.data
        out = _outputs(getattr(model, "module", model), d, device)
        loss, _ = multitask_loss(out, torch.from_numpy(d.labels.astype(np.float32)), torch.from_numpy(d.targets),
                                 self.opts.lam, self.pos_weight)
        o = out.double().numpy()
        s = hold_scores(1 / (1 + np.exp(-o[:, :2])), o[:, 2:], d.labels, d.targets, d.sizes)
        res = {"val_loss": float(loss)}
        for c in ("foot", "hand"):
            for k in ("f1", "balanced_error", "error", "reg_px"):
                res[f"val_{c}_{k}"] = float(s[c][k])
        res["val_f1"] = 0.5 * (res["val_foot_f1"] + res["val_hand_f1"])
        return res

    def card_info(self) -> dict:
        return _card_info(self.opts, self.sessions, self.opts.val_sessions, self.train_data, self.val_data,
                          self.store_versions, self.pos_weight.tolist())


def input_scale(data: HoldImages, channels: list[str], n: int = 4096) -> list[float]:
    """1 / the standard deviation of each input channel over (up to ``n``, a fixed draw) training patches,
    4 significant digits: doc 004's normalisation leaves the depth channel at a few thousandths
    (relief of centimetres over a 7.6 m range) beside an intensity in [-1, 1]; with Adam's steps of
    about lr per weight, 1,200 steps cannot grow the depth weights by the ~100x (the intensity's by
    ~7x) that unit inputs would need."""
    from .networks import CHANNELS

    if len(data) == 0:
        raise ValueError("input_scale: no training patches")
    pick = np.random.default_rng(4005).choice(len(data), min(int(n), len(data)), replace=False)
    x = data.images[np.sort(pick)]
    out = []
    for c in channels:
        sd = float(np.std(x[:, CHANNELS.index(c)], dtype=np.float64))
        if not np.isfinite(sd) or sd <= 0:
            raise ValueError(f"input_scale: the {c} channel of the training patches is constant")
        out.append(float(f"{1.0 / sd:.4g}"))
    return out


def _outputs(net, d: HoldImages, device) -> torch.Tensor:
    """(N, 6) outputs of ``net`` on the patches of ``d`` in eval mode (its mode restored after)."""
    from .predict import network_outputs

    if device is not None and torch.device(device).type != "cpu":
        mode = net.training
        net.eval()
        try:
            with torch.inference_mode():
                return torch.cat([net(torch.from_numpy(d.images[a:a + 512].astype(np.float32)).to(device),
                                      torch.from_numpy(d.side[a:a + 512]).to(device)).cpu()
                                  for a in range(0, len(d), 512)])
        finally:
            net.train(mode)
    return network_outputs(net, d.images, d.side)


def _card_info(o: HoldsOptions, sessions, val_sessions, train_data, val_data, store_versions, pos_weight) -> dict:
    from terrainstudio.learn.checkpoint import session_content_hash

    data = [{"name": Path(p).name, "path": str(p), "hash": session_content_hash(p), "split": "train"} for p in sessions]
    data += [{"name": Path(p).name, "path": str(p), "hash": session_content_hash(p), "split": "val"}
             for p in (val_sessions or [])]
    terrains = sorted({i["terrain"] for i in train_data.info})
    return {
        "method": o.method,
        "robot": ROBOT,
        "input_channels": o.input_channels(),
        "data": data,
        "extra": {"doc": "004", "options": o.to_dict(), "terrains": terrains,
                  "train_patches": len(train_data), "val_patches": len(val_data),
                  "train_positive_rate": dict(zip(("foot", "hand"), train_data.positive_rate())),
                  "val_positive_rate": dict(zip(("foot", "hand"), val_data.positive_rate())),
                  "pos_weight": dict(zip(("foot", "hand"), pos_weight)),
                  "label_store_versions": store_versions,
                  "positives": "a patch is positive when its central 80 % holds more than 20 hold pixels "
                               "(doc 004 sec. III-C); rates over patches with depth"},
    }


def train_holds(sessions, options: HoldsOptions, config, on_progress=None, should_stop=None, **kw):
    """Train one hold model (``svm``: :func:`fit_linear`); returns ``(out_dir, card)``. A CNN's
    selected checkpoint is stored in float16 when ``options.half`` (:func:`halve_checkpoint`)."""
    if options.method == "svm":
        return fit_linear(sessions, options, config.out_dir, seed=config.seed, **kw)
    from terrainstudio.learn.trainer import train

    task = HoldsTask(sessions, options, seed=config.seed, **kw)
    res = train(task, config, on_progress=on_progress, should_stop=should_stop)
    card = halve_checkpoint(res.best_dir) if options.half else res.card
    return res.best_dir, card


def halve_checkpoint(path):
    """Rewrite a CNN checkpoint's weights in float16 (half the bytes: 3.6 instead of 7.1 MB; the 2943
    x 500 first fully connected layer is most of them). ``load_checkpoint`` casts them back to the
    network's float32; the card records ``extra.weights_dtype``. Returns the new card."""
    import json

    from safetensors.torch import load_file

    from terrainstudio.learn.checkpoint import WEIGHTS_FILE, read_card, save_checkpoint

    path = Path(path)
    card = read_card(path)
    state = {k: (v.half() if v.is_floating_point() else v) for k, v in load_file(str(path / WEIGHTS_FILE)).items()}
    hist = path / "history.jsonl"
    history = [json.loads(line) for line in hist.read_text().splitlines() if line.strip()] if hist.is_file() else None
    card.extra = {**card.extra, "weights_dtype": "float16"}
    save_checkpoint(path, state, card, history=history)
    return card


def fit_linear_model(X: np.ndarray, labels: np.ndarray, targets: np.ndarray, c: float = 0.1,
                     seed: int = 0) -> networks.LinearHoldModel:
    """Fit the sec. III-E linear baseline with scikit-learn and copy its fitted parameters into a
    :class:`~.networks.LinearHoldModel` (float64; no pickle). X: (N, F) features; labels: (N, 2);
    targets: (N, 4). ``StandardScaler``; per class a ``LinearSVC(C=c, class_weight="balanced")``
    (a constant decision when the class has one label only); per coordinate a ``Ridge(alpha=1)``
    on that class's positives (at least 2; else the constant 0.5)."""
    from sklearn.linear_model import Ridge
    from sklearn.preprocessing import StandardScaler
    from sklearn.svm import LinearSVC

    scaler = StandardScaler().fit(X)
    Z = scaler.transform(X)
    model = networks.LinearHoldModel(X.shape[1])
    sd = {k: v.clone() for k, v in model.state_dict().items()}
    sd["mean"] = torch.from_numpy(scaler.mean_.astype(np.float64))
    sd["scale"] = torch.from_numpy(scaler.scale_.astype(np.float64))
    for k in range(2):
        y = labels[:, k].astype(int)
        if 0 < y.sum() < len(y):
            svm = LinearSVC(C=c, class_weight="balanced", dual=False, max_iter=5000, random_state=seed).fit(Z, y)
            sd["w_cls"][k] = torch.from_numpy(svm.coef_[0].astype(np.float64))
            sd["b_cls"][k] = float(svm.intercept_[0])
        else:
            sd["w_cls"][k] = 0.0
            sd["b_cls"][k] = 1.0 if y.sum() else -1.0
        pos = labels[:, k] > 0
        for j in range(2):
            if pos.sum() >= 2:
                r = Ridge(alpha=1.0).fit(Z[pos], targets[pos, 2 * k + j])
                sd["w_reg"][2 * k + j] = torch.from_numpy(r.coef_.astype(np.float64))
                sd["b_reg"][2 * k + j] = float(r.intercept_)
    model.load_state_dict(sd)
    return model.eval()


def fit_linear(sessions, options: HoldsOptions, out_dir, seed: int = 0, hold_store=None, images=None,
               store_versions=None, split: tuple[HoldImages, HoldImages] | None = None):
    """Fit the sec. III-E baseline (scikit-learn: ``StandardScaler``, ``LinearSVC`` per class with
    balanced class weights, ``Ridge`` per coordinate on the positives; on the patches and their
    mirror images) and write it as a checkpoint of :class:`~.networks.LinearHoldModel`."""
    from terrainstudio.learn.checkpoint import ModelCard, git_commit, save_checkpoint

    from .features import hold_features

    t0 = time.time()
    o = options
    train_data, val_data = split or load_split([str(p) for p in sessions], o, hold_store, images)
    dep = train_data.images[:, 1].astype(np.float32)
    tilt = train_data.tilt.astype(np.float64)
    X = np.concatenate([hold_features(dep, tilt), hold_features(dep[:, :, ::-1], tilt)])
    lab = np.concatenate([train_data.labels, train_data.labels])
    tg = np.concatenate([train_data.targets, train_data.targets])
    tg[len(train_data):, [0, 2]] = 1.0 - tg[len(train_data):, [0, 2]]
    model = fit_linear_model(X, lab, tg, c=o.svm_c, seed=seed)
    card = ModelCard(name=Path(out_dir).name, task="holds", method="svm", robot=ROBOT,
                     architecture={**o.architecture(), "module": networks.__name__}, input_channels=o.input_channels(),
                     data=[], config={"task": o.to_dict(), "seed": seed}, git_commit=git_commit(), metrics={},
                     train_time_s=0.0, n_parameters=0, weights_sha256="", created="")
    info = _card_info(o, [str(p) for p in sessions], o.val_sessions, train_data, val_data, store_versions or {}, [1.0, 1.0])
    card.data = info["data"]
    card.extra = {**info["extra"], "sklearn": {"scaler": "StandardScaler", "classifier": f"LinearSVC(C={o.svm_c}, "
                                                "class_weight='balanced')", "regression": "Ridge(alpha=1)"}}
    if len(val_data):
        s = _evaluate(model, card, val_data)
        card.metrics = {f"val_{c}_{k}": float(s[c][k]) for c in ("foot", "hand") for k in ("f1", "balanced_error", "error", "reg_px")}
        card.metrics["val_f1"] = 0.5 * (card.metrics["val_foot_f1"] + card.metrics["val_hand_f1"])
        card.metrics = {k: (v if np.isfinite(v) else None) for k, v in card.metrics.items()}  # strict JSON
    card.train_time_s = time.time() - t0
    save_checkpoint(out_dir, model, card)
    return Path(out_dir), card


def train_table_ii(sessions, methods, options: HoldsOptions, config, out_root, seeds=(0,), on_progress=None,
                   should_stop=None, **kw) -> list[tuple[Path, object]]:
    """Train the Table II rows ``methods`` on one loaded split (the data are cut once): model
    ``out_root/holds_<method>`` (seed ``s`` other than the first: ``holds_<method>_s<s>``)."""
    split = load_split(sessions, options, kw.get("hold_store"), kw.get("images"))
    out = []
    for seed in seeds:
        for m in methods:
            name = f"holds_{m}" + ("" if seed == seeds[0] else f"_s{seed}")
            cfg = dataclasses.replace(config, out_dir=Path(out_root) / name, seed=int(seed), name=name)
            opts = dataclasses.replace(options, method=m)
            out.append(train_holds(sessions, opts, cfg, on_progress, should_stop, split=split, **kw))
    return out
