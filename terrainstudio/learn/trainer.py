"""One trainer for every learned model: config, seeding, Adam, validation-based selection, resume, DDP.

``train(task, cfg)`` trains the network of a ``TrainTask`` and writes into ``cfg.out_dir``:

* the selected (best on validation) checkpoint: ``model.safetensors``, ``card.json``, ``README.md``,
  ``loss_curve.png`` (see ``checkpoint.py``);
* ``history.jsonl``: one JSON object per epoch (``"kind": "epoch"``) and, with
  ``cfg.log_every_steps``, per N optimiser steps (``"kind": "step"``);
* ``last/``: the resume state (``state.safetensors``: model, Adam state, RNG states;
  ``state.json``: epoch, step, position in the epoch, history, best so far) -- never a pickle.

Under ``torchrun`` (``WORLD_SIZE`` > 1) it joins / creates the process group (gloo on the CPU,
nccl on CUDA), shards the data with ``DistributedSampler``, wraps the model in
``DistributedDataParallel``, averages the training metrics over the ranks and writes only on
rank 0. ``cfg.batch_size`` is per process: the global batch is ``batch_size * WORLD_SIZE``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import json
import math
import os
import random
import shutil
import time
import warnings
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader, Dataset, DistributedSampler, default_collate

from .checkpoint import (
    ModelCard,
    _atomic_write,
    _jsonable,
    architecture_module,
    build_model,
    check_state_matches,
    git_commit,
    read_card,
    save_checkpoint,
    state_to_cpu,
)

__all__ = ["BaseTrainTask", "TrainConfig", "TrainResult", "TrainTask", "seed_everything", "train"]

LAST_DIR = "last"
HISTORY_FILE = "history.jsonl"
_STATE_VERSION = 1
_BEST_FILES = ("model.safetensors", "card.json", "README.md", "loss_curve.png", HISTORY_FILE)


LR_DECAYS = ("none", "cosine")


def scheduled_lr(cfg: "TrainConfig", step: int) -> float:
    """Learning rate of optimiser step ``step`` (0-based): ``cfg.lr`` throughout (``lr_decay="none"``),
    or ``lr * (1 + cos(pi * step / max_steps)) / 2`` (``"cosine"``: ``lr`` at the first step, 0 at
    ``max_steps``)."""
    if cfg.lr_decay == "none":
        return float(cfg.lr)
    t = min(max(int(step), 0), int(cfg.max_steps)) / float(cfg.max_steps)
    return float(cfg.lr) * 0.5 * (1.0 + math.cos(math.pi * t))


@dataclass
class TrainConfig:
    """Everything the trainer needs besides the task; stored in every model card."""

    out_dir: str | Path
    epochs: int = 10
    batch_size: int = 8  # per process (global batch = batch_size * WORLD_SIZE)
    lr: float = 1e-4  # doc 000: Adam, learning rate 1e-4
    lr_decay: str = "none"  # "none" (constant) | "cosine" (half a cosine from lr to 0 over max_steps)
    weight_decay: float = 0.0
    seed: int = 0
    device: str = "auto"  # "auto": cuda if available else cpu; "cpu"; "cuda" / "cuda:i"
    threads: int | None = None  # torch.set_num_threads on the CPU
    num_workers: int = 0
    max_steps: int | None = None  # stop after this many optimiser steps in all (smoke runs)
    time_limit_s: float | None = None  # stop after this much wall time in this call
    val_every_epochs: int = 1
    select_metric: str = "val_loss"  # checkpoint selection on the validation set
    select_mode: str = "min"  # or "max"
    grad_clip: float | None = None  # max global gradient norm
    resume: bool = False  # continue from out_dir/last/ if present
    progress: bool = True  # tqdm bar (rank 0 only)
    log_every_steps: int | None = None  # also write a "step" record every N steps
    checkpoint_every_steps: int | None = None  # also save last/ every N steps (long epochs)
    keep_last: bool = True  # keep last/ after a completed run (remove it before shipping)
    deterministic: bool = False  # torch.use_deterministic_algorithms (warn only)
    find_unused_parameters: bool = False  # DDP option
    name: str | None = None  # model card name (default: the out_dir's name)

    def __post_init__(self) -> None:
        problems = []
        if self.epochs < 1:
            problems.append(f"epochs must be >= 1 (got {self.epochs})")
        if self.batch_size < 1:
            problems.append(f"batch_size must be >= 1 (got {self.batch_size})")
        if not self.lr > 0:
            problems.append(f"lr must be > 0 (got {self.lr})")
        if self.val_every_epochs < 1:
            problems.append(f"val_every_epochs must be >= 1 (got {self.val_every_epochs})")
        if self.select_mode not in ("min", "max"):
            problems.append(f"select_mode must be 'min' or 'max' (got {self.select_mode!r})")
        if self.max_steps is not None and self.max_steps < 1:
            problems.append(f"max_steps must be >= 1 or None (got {self.max_steps})")
        if self.lr_decay not in LR_DECAYS:
            problems.append(f"lr_decay must be one of {list(LR_DECAYS)} (got {self.lr_decay!r})")
        elif self.lr_decay != "none" and self.max_steps is None:
            problems.append(f"lr_decay {self.lr_decay!r} needs max_steps (the length it decays over)")
        if self.grad_clip is not None and not self.grad_clip > 0:
            problems.append(f"grad_clip must be > 0 or None (got {self.grad_clip})")
        for k in ("log_every_steps", "checkpoint_every_steps"):
            v = getattr(self, k)
            if v is not None and v < 1:
                problems.append(f"{k} must be >= 1 or None (got {v})")
        if problems:
            raise ValueError("invalid TrainConfig: " + "; ".join(problems))

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["out_dir"] = str(self.out_dir)
        return d


@runtime_checkable
class TrainTask(Protocol):
    """What a model contributes to the trainer (see ``BaseTrainTask`` for the optional parts)."""

    name: str

    def build_model(self) -> nn.Module: ...

    def architecture(self) -> dict: ...  # {"name": registered name, "kwargs": {...}} (JSON)

    def train_dataset(self) -> Dataset: ...

    def val_dataset(self) -> Dataset | None: ...

    def collate(self, samples: list) -> Any: ...

    def training_step(self, model: nn.Module, batch: Any, device: torch.device) -> tuple[torch.Tensor, dict[str, float]]: ...

    def validate(self, model: nn.Module, dataset: Dataset, device: torch.device) -> dict[str, float]: ...

    def card_info(self) -> dict: ...

    def set_epoch(self, epoch: int) -> None: ...


class BaseTrainTask:
    """Defaults for the optional parts of ``TrainTask``; subclass and fill in the rest.

    A subclass that sets ``self._train`` (and ``self._val``) and ``self.seed`` and defines
    ``architecture()`` gets ``build_model`` (the registered architecture, its initial weights drawn
    after ``torch.manual_seed(seed)``), ``train_dataset`` and ``val_dataset`` from here.
    """

    name = "task"
    seed = 0
    _train: Dataset | None = None
    _val: Dataset | None = None

    def build_model(self) -> nn.Module:
        from .checkpoint import build_model

        torch.manual_seed(self.seed)
        return build_model(self.architecture())

    def train_dataset(self) -> Dataset:
        if self._train is None:
            raise NotImplementedError(f"{type(self).__name__}: set self._train or override train_dataset()")
        return self._train

    def val_dataset(self) -> Dataset | None:
        return self._val

    def collate(self, samples: list) -> Any:
        return default_collate(samples)

    def card_info(self) -> dict:
        return {}

    def set_epoch(self, epoch: int) -> None:
        return None


@dataclass
class TrainResult:
    best_dir: Path  # cfg.out_dir: the selected checkpoint
    card: ModelCard
    history: list[dict]  # as in out_dir/history.jsonl
    stopped: str | None = None  # "max_steps" / "time_limit" / "cancelled" when a cap or a cancel ended the run early
    last_dir: Path | None = None  # the resume state (None when removed)


# --------------------------------------------------------------------------------------------
# seeding and RNG state


def seed_everything(seed: int) -> None:
    """Seed Python's ``random``, NumPy's global generator and torch (CPU and every CUDA device)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _rng_state() -> tuple[dict[str, torch.Tensor], dict]:
    name, keys, pos, has_gauss, cached = np.random.get_state()
    tensors = {
        "rng.torch": torch.get_rng_state(),
        "rng.numpy.keys": torch.from_numpy(np.asarray(keys, dtype=np.int64).copy()),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"rng.cuda.{i}"] = s
    version, internal, gauss_next = random.getstate()
    meta = {
        "python": [version, list(internal), gauss_next],
        "numpy": {"name": name, "pos": int(pos), "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
    }
    return tensors, meta


def _set_rng_state(tensors: dict[str, torch.Tensor], meta: dict) -> None:
    torch.set_rng_state(tensors["rng.torch"])
    n = meta["numpy"]
    np.random.set_state(
        (n["name"], tensors["rng.numpy.keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached_gaussian"])
    )
    version, internal, gauss_next = meta["python"]
    random.setstate((version, tuple(internal), gauss_next))
    cuda = sorted((int(k.rsplit(".", 1)[1]), v) for k, v in tensors.items() if k.startswith("rng.cuda."))
    if cuda and torch.cuda.is_available() and len(cuda) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all([v for _, v in cuda])


@contextlib.contextmanager
def _preserved_rng() -> Iterator[None]:
    """Run a block (validation) without moving any random stream of the training."""
    tensors, meta = _rng_state()
    try:
        yield
    finally:
        _set_rng_state(tensors, meta)


# --------------------------------------------------------------------------------------------
# distributed context


@dataclass
class _Dist:
    world: int = 1
    rank: int = 0
    local_rank: int = 0
    created_group: bool = False

    @property
    def main(self) -> bool:
        return self.rank == 0


def _resolve_device(spec: str, local_rank: int, world: int) -> torch.device:
    if spec == "auto":
        spec = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(spec)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device {spec!r} asked for, but CUDA is not available")
        if dev.index is None:
            dev = torch.device("cuda", local_rank if world > 1 else torch.cuda.current_device())
        torch.cuda.set_device(dev)
    return dev


def _setup_distributed(cfg: TrainConfig) -> tuple[_Dist, torch.device]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    ctx = _Dist(world=world, rank=int(os.environ.get("RANK", "0")), local_rank=int(os.environ.get("LOCAL_RANK", "0")))
    device = _resolve_device(cfg.device, ctx.local_rank, world)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
        ctx.created_group = True
    if world > 1:
        ctx.rank, ctx.world = dist.get_rank(), dist.get_world_size()
    return ctx, device


def _all_reduce(values: list[float], ctx: _Dist, device: torch.device, op: str = "sum") -> list[float]:
    if ctx.world == 1:
        return values
    t = torch.tensor(values, dtype=torch.float64, device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX if op == "max" else dist.ReduceOp.SUM)
    return t.tolist()


# --------------------------------------------------------------------------------------------
# training state and resume files


@dataclass
class _State:
    epoch: int = 0  # completed epochs
    batch_in_epoch: int = 0  # batches done in the current epoch
    step: int = 0  # optimiser steps in all
    train_time_s: float = 0.0
    history: list[dict] = field(default_factory=list)
    acc: dict[str, float] = field(default_factory=dict)  # running sums of the current epoch
    best_value: float | None = None
    best_metrics: dict | None = None


def _optimizer_to_flat(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    sd = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    other: dict[str, dict] = {}
    for idx, st in sd["state"].items():
        for k, v in st.items():
            if torch.is_tensor(v):
                tensors[f"optim.{idx}.{k}"] = v.detach().to("cpu", copy=True).contiguous()
            else:
                other.setdefault(str(idx), {})[k] = v
    return tensors, {"param_groups": _jsonable(sd["param_groups"]), "other": _jsonable(other)}


def _optimizer_from_flat(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], meta: dict) -> None:
    state: dict[int, dict] = {}
    for k, v in tensors.items():
        if k.startswith("optim."):
            _, idx, name = k.split(".", 2)
            state.setdefault(int(idx), {})[name] = v
    for idx, st in meta["other"].items():
        state.setdefault(int(idx), {}).update(st)
    groups = []
    for g in meta["param_groups"]:
        g = dict(g)
        if isinstance(g.get("betas"), list):
            g["betas"] = tuple(g["betas"])
        groups.append(g)
    opt.load_state_dict({"state": state, "param_groups": groups})


def _save_last(last: Path, model: nn.Module, opt: torch.optim.Optimizer, st: _State, info: dict) -> None:
    from safetensors.torch import save

    last.mkdir(parents=True, exist_ok=True)
    tensors = {f"model.{k}": v for k, v in state_to_cpu(model).items()}
    opt_tensors, opt_meta = _optimizer_to_flat(opt)
    rng_tensors, rng_meta = _rng_state()
    tensors.update(opt_tensors)
    tensors.update(rng_tensors)
    data = save(tensors, metadata={"format": "pt"})
    meta = {
        "state_version": _STATE_VERSION,
        **info,
        "epoch": st.epoch,
        "batch_in_epoch": st.batch_in_epoch,
        "step": st.step,
        "train_time_s": st.train_time_s,
        "acc": st.acc,
        "best_value": st.best_value,
        "best_metrics": st.best_metrics,
        "history": st.history,
        "rng": rng_meta,
        "optimizer": opt_meta,
        "tensors_sha256": hashlib.sha256(data).hexdigest(),
    }
    _atomic_write(last / "state.safetensors", data)
    _atomic_write(last / "state.json", (json.dumps(_jsonable(meta)) + "\n").encode())


def _load_last(last: Path) -> tuple[dict, dict[str, torch.Tensor]]:
    from safetensors.torch import load

    try:
        meta = json.loads((last / "state.json").read_text())
        data = (last / "state.safetensors").read_bytes()
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"resume state {last} cannot be read ({e})") from e
    if meta.get("state_version") != _STATE_VERSION:
        raise ValueError(f"resume state {last} has version {meta.get('state_version')!r}, not {_STATE_VERSION}")
    if hashlib.sha256(data).hexdigest() != meta.get("tensors_sha256"):
        raise ValueError(f"resume state {last}: state.safetensors does not match state.json (interrupted write?)")
    try:
        tensors = load(data)
    except Exception as e:
        raise ValueError(f"resume state {last}: state.safetensors is not a valid safetensors file ({e})") from e
    return meta, tensors


# --------------------------------------------------------------------------------------------
# the trainer


def train(task: TrainTask, cfg: TrainConfig, on_progress: Callable[[str, int, int], None] | None = None,
          should_stop: Callable[[], bool] | None = None) -> TrainResult:
    """Train ``task``'s network as ``cfg`` says; returns the selected checkpoint and the history.

    ``on_progress(stage, done, total)`` is called after every optimiser step (rank 0; ``stage`` names
    the epoch, done / total count its batches): the job service's progress callback. When
    ``should_stop()`` turns true the run stops after that step as at a cap (validated, the selected
    checkpoint and ``last/`` written) with ``TrainResult.stopped == "cancelled"``.
    """
    threads = torch.get_num_threads()
    deterministic = (torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled())
    benchmark = torch.backends.cudnn.benchmark
    ctx, device = _setup_distributed(cfg)
    try:
        result = _train(task, cfg, ctx, device, on_progress, should_stop)
        if ctx.world > 1:
            dist.barrier()
        return result
    finally:
        if ctx.created_group and dist.is_initialized():
            dist.destroy_process_group()
        # process-wide torch settings go back to what they were
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(deterministic[0], warn_only=deterministic[1])
        torch.backends.cudnn.benchmark = benchmark


def _metric_name(k: str) -> str:
    return k if k.startswith("train_") else f"train_{k}"


def _train(task: TrainTask, cfg: TrainConfig, ctx: _Dist, device: torch.device, on_progress=None, should_stop=None) -> TrainResult:
    out = Path(cfg.out_dir)
    last = out / LAST_DIR
    if cfg.threads and device.type == "cpu":
        torch.set_num_threads(cfg.threads)
    if cfg.deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)
        torch.backends.cudnn.benchmark = False

    # the network: identical initialisation on every rank, checked against the registry
    seed_everything(cfg.seed)
    model = task.build_model()
    arch = _jsonable(dict(task.architecture()))
    if "name" not in arch:
        raise ValueError(f"task {task.name!r}: architecture() must return {{'name': ..., 'kwargs': {{...}}}}")
    arch.setdefault("kwargs", {})
    if arch.get("module") is None:
        arch["module"] = architecture_module(arch["name"])
    with _preserved_rng():
        reference = build_model(arch)
    check_state_matches(reference, model.state_dict(), where=f"task {task.name!r}: build_model()")
    del reference
    seed_everything(cfg.seed + 100_003 * ctx.rank)
    model.to(device)
    params = [p for p in model.parameters() if p.requires_grad]
    if not params:
        raise ValueError(f"task {task.name!r}: the network has no trainable parameters")
    opt = torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay)

    train_ds = task.train_dataset()
    val_ds = task.val_dataset()
    if len(train_ds) == 0:
        raise ValueError(f"task {task.name!r}: the training set is empty")
    if val_ds is not None and len(val_ds) == 0:
        raise ValueError(f"task {task.name!r}: the validation set is empty (return None for no validation)")
    collate = getattr(task, "collate", None) or default_collate

    # fresh start or resume
    st = _State()
    found = bool(cfg.resume and (last / "state.json").is_file())
    if ctx.world > 1:
        n_found = _all_reduce([float(found)], ctx, device)[0]
        if n_found not in (0, ctx.world):
            raise ValueError(f"resume state {last} is visible to {int(n_found)} of {ctx.world} ranks (share out_dir)")
    info = {"task": task.name, "architecture": arch, "world_size": ctx.world, "config": cfg.to_dict()}
    if found:
        _resume(last, st, model, opt, info, cfg, ctx)
    elif ctx.main:
        out.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(last, ignore_errors=True)
        for name in _BEST_FILES:
            (out / name).unlink(missing_ok=True)
    if ctx.main:
        out.mkdir(parents=True, exist_ok=True)
        _atomic_write(out / HISTORY_FILE, "".join(json.dumps(r, allow_nan=False) + "\n" for r in st.history).encode())

    net = model
    if ctx.world > 1:
        net = nn.parallel.DistributedDataParallel(
            model,
            device_ids=[device.index] if device.type == "cuda" else None,
            find_unused_parameters=cfg.find_unused_parameters,
        )
    sampler = DistributedSampler(
        train_ds, num_replicas=ctx.world, rank=ctx.rank, shuffle=True, seed=cfg.seed, drop_last=False
    )
    started = time.monotonic()
    time_before = st.train_time_s
    stopped: str | None = None

    def log(record: dict) -> None:
        record = _jsonable(record)  # non-finite values become null, in memory as in the file
        st.history.append(record)
        if ctx.main:
            with open(out / HISTORY_FILE, "a") as f:
                f.write(json.dumps(record, allow_nan=False) + "\n")

    def save_last() -> None:
        st.train_time_s = time_before + time.monotonic() - started
        if ctx.main:
            _save_last(last, model, opt, st, info)

    from tqdm.auto import tqdm

    while st.epoch < cfg.epochs and stopped is None:
        if cfg.max_steps is not None and st.step >= cfg.max_steps:  # a resumed run already at its cap
            stopped = "max_steps"
            break
        epoch = st.epoch
        sampler.set_epoch(epoch)
        if hasattr(task, "set_epoch"):
            task.set_epoch(epoch)
        indices = list(sampler)
        batches = [indices[i : i + cfg.batch_size] for i in range(0, len(indices), cfg.batch_size)]
        loader = DataLoader(
            train_ds,
            batch_sampler=batches[st.batch_in_epoch :],
            collate_fn=collate,
            num_workers=cfg.num_workers,
            generator=torch.Generator().manual_seed(cfg.seed * 1_000_003 + epoch + 7_919 * ctx.rank),
        )
        model.train()
        bar = tqdm(
            total=len(batches),
            initial=st.batch_in_epoch,
            desc=f"{task.name} epoch {epoch + 1}/{cfg.epochs}",
            disable=not (cfg.progress and ctx.main),
            dynamic_ncols=True,
            leave=False,
        )
        for batch in loader:
            loss, metrics = task.training_step(net, batch, device)
            if ctx.world == 1 and not torch.isfinite(loss.detach()):
                raise FloatingPointError(
                    f"task {task.name!r}: non-finite training loss {loss.item()} at epoch {epoch + 1}, step {st.step + 1}"
                )
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip is not None:
                nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            if cfg.lr_decay != "none":  # from the step count alone: a resumed run continues the schedule
                for g in opt.param_groups:
                    g["lr"] = scheduled_lr(cfg, st.step)
            opt.step()
            st.step += 1
            st.batch_in_epoch += 1
            values = {"train_loss": float(loss.detach())}
            values.update({_metric_name(k): float(v) for k, v in metrics.items()})
            st.acc["n"] = st.acc.get("n", 0.0) + 1.0
            for k, v in values.items():
                st.acc[k] = st.acc.get(k, 0.0) + v
            bar.update(1)
            bar.set_postfix(loss=f"{values['train_loss']:.4g}", refresh=False)
            if cfg.log_every_steps and st.step % cfg.log_every_steps == 0:
                log({"kind": "step", "epoch": epoch + 1, "step": st.step, **values})
            if on_progress is not None and ctx.main:
                on_progress(f"{task.name} epoch {epoch + 1}/{cfg.epochs}", st.batch_in_epoch, len(batches))
            if cfg.max_steps is not None and st.step >= cfg.max_steps:
                stopped = "max_steps"
            elif should_stop is not None and should_stop():
                stopped = "cancelled"
            elif cfg.time_limit_s is not None:
                over = float(time.monotonic() - started >= cfg.time_limit_s)
                if _all_reduce([over], ctx, device, op="max")[0] > 0:
                    stopped = "time_limit"
            if stopped:
                break
            if cfg.checkpoint_every_steps and st.step % cfg.checkpoint_every_steps == 0 and st.batch_in_epoch < len(batches):
                save_last()
        bar.close()

        done = st.batch_in_epoch >= len(batches)
        keys = sorted(k for k in st.acc if k != "n")
        if ctx.world > 1:
            sig = float(zlib.crc32(",".join(keys).encode()))
            hi = _all_reduce([sig, -sig], ctx, device, op="max")
            if hi[0] != -hi[1]:
                raise ValueError(f"task {task.name!r}: training_step returned other metric names on other ranks ({keys})")
        sums = _all_reduce([st.acc.get("n", 0.0)] + [st.acc[k] for k in keys], ctx, device)
        record: dict[str, Any] = {
            "kind": "epoch",
            "epoch": epoch + 1,
            "epoch_float": epoch + st.batch_in_epoch / len(batches),
            "step": st.step,
        }
        record.update({k: s / max(sums[0], 1.0) for k, s in zip(keys, sums[1:])})
        if not math.isfinite(record.get("train_loss", 0.0)):
            raise FloatingPointError(f"task {task.name!r}: non-finite mean training loss in epoch {epoch + 1}")
        if done:
            st.epoch += 1
            st.batch_in_epoch = 0
            st.acc = {}
        else:
            record["partial"] = True
        record["lr"] = scheduled_lr(cfg, max(st.step - 1, 0))  # that of the epoch's last step

        if stopped or st.epoch % cfg.val_every_epochs == 0 or st.epoch == cfg.epochs:
            model.eval()
            with _preserved_rng(), torch.no_grad():
                vm = task.validate(model, val_ds, device) if val_ds is not None else {}
            model.train()
            vm = {k: float(v) for k, v in vm.items()}
            if val_ds is not None and cfg.select_metric not in vm:
                raise ValueError(
                    f"task {task.name!r}: validate() returned {sorted(vm)}, without select_metric {cfg.select_metric!r}"
                )
            record.update(vm)
            value = vm.get(cfg.select_metric, float("nan"))
            if val_ds is None or st.best_metrics is None:
                better = True  # no validation set: the latest model; else the first one until a finite value
            elif not math.isfinite(value):
                better = False
            elif st.best_value is None:
                better = True
            else:
                better = value < st.best_value if cfg.select_mode == "min" else value > st.best_value
            st.train_time_s = time_before + time.monotonic() - started
            record["time_s"] = st.train_time_s
            if better:
                st.best_value = value if math.isfinite(value) else None
                st.best_metrics = {
                    **vm,
                    **{k: v for k, v in record.items() if k.startswith("train_")},
                    "epoch": record["epoch"],
                    "step": st.step,
                }
                record["selected"] = True
            log(record)
            if better and ctx.main:
                card = _make_card(task, cfg, arch, st)
                save_checkpoint(out, model, card, st.history)
        else:
            st.train_time_s = time_before + time.monotonic() - started
            record["time_s"] = st.train_time_s
            log(record)
        save_last()
        if cfg.progress and ctx.main:
            shown = ", ".join(f"{k} {v:.4g}" for k, v in record.items() if k.startswith(("train_loss", "val_")))
            tqdm.write(
                f"{task.name} epoch {record['epoch']}/{cfg.epochs}{' (partial)' if record.get('partial') else ''}: "
                f"{shown}{'  [selected]' if record.get('selected') else ''}"
            )

    if ctx.world > 1:
        dist.barrier()
    completed = stopped is None
    if ctx.main and completed and not cfg.keep_last:
        shutil.rmtree(last, ignore_errors=True)
    if ctx.world > 1:
        dist.barrier()
    try:
        card = read_card(out)
    except ValueError:
        if ctx.main:
            raise
        card = _make_card(task, cfg, arch, st)  # rank > 0 on a node without rank 0's out_dir
    return TrainResult(
        best_dir=out,
        card=card,
        history=list(st.history),
        stopped=stopped,
        last_dir=last if last.is_dir() else None,
    )


def _resume(last: Path, st: _State, model: nn.Module, opt: torch.optim.Optimizer, info: dict, cfg: TrainConfig, ctx: _Dist) -> None:
    meta, tensors = _load_last(last)
    if meta.get("task") != info["task"]:
        raise ValueError(f"resume state {last} is of task {meta.get('task')!r}, not {info['task']!r}")
    old_arch = {k: v for k, v in meta.get("architecture", {}).items() if k != "module"}
    new_arch = {k: v for k, v in info["architecture"].items() if k != "module"}
    if old_arch != new_arch:
        raise ValueError(f"resume state {last} has architecture {old_arch}, the task now builds {new_arch}")
    model_state = {k[len("model.") :]: v for k, v in tensors.items() if k.startswith("model.")}
    check_state_matches(model, model_state, where=f"resume state {last}")
    model.load_state_dict(model_state, strict=True)
    _optimizer_from_flat(opt, tensors, meta["optimizer"])
    st.epoch = int(meta["epoch"])
    st.batch_in_epoch = int(meta["batch_in_epoch"])
    st.step = int(meta["step"])
    st.train_time_s = float(meta["train_time_s"])
    st.acc = {k: float(v) for k, v in meta["acc"].items() if v is not None}
    st.best_value = meta["best_value"]
    st.best_metrics = meta["best_metrics"]
    st.history = list(meta["history"])
    old_cfg = meta.get("config", {})
    same_split = meta.get("world_size") == ctx.world and old_cfg.get("batch_size") == cfg.batch_size and old_cfg.get("seed") == cfg.seed
    if st.batch_in_epoch and not same_split:
        warnings.warn(
            f"resume state {last}: WORLD_SIZE, batch_size or seed changed inside epoch {st.epoch + 1}; that epoch restarts",
            stacklevel=3,
        )
        st.batch_in_epoch = 0
        st.acc = {}
    if ctx.world == 1 and meta.get("world_size") == 1:
        _set_rng_state(tensors, meta["rng"])
    else:  # each rank's own streams are not stored: reseed them from (seed, rank, step)
        seed_everything(cfg.seed + 100_003 * ctx.rank + 7_919 * st.step)


@functools.lru_cache(maxsize=1)
def _git_commit_once() -> str | None:
    return git_commit()


def _make_card(task: TrainTask, cfg: TrainConfig, arch: dict, st: _State) -> ModelCard:
    info = dict(task.card_info() if hasattr(task, "card_info") else {})
    config = cfg.to_dict()
    if info.get("options"):
        config["task"] = _jsonable(info["options"])
    return ModelCard(
        name=cfg.name or Path(cfg.out_dir).name,
        task=task.name,
        method=str(info.get("method", task.name)),
        robot=str(info.get("robot", "")),
        architecture=arch,
        input_channels=list(info.get("input_channels", [])),
        data=_jsonable(list(info.get("data", []))),
        config=config,
        git_commit=_git_commit_once(),
        metrics=_jsonable(dict(st.best_metrics or {})),
        train_time_s=round(st.train_time_s, 3),
        n_parameters=0,
        weights_sha256="",
        created="",
        extra=_jsonable(dict(info.get("extra", {}))),
    )
