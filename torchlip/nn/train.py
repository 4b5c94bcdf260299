"""Training of the neural lip model: :func:`train_neural` (``[model] kind = "neural"``).

Recipe (all settings in ``[neural]``, :class:`~torchlip.nn.config.NeuralConfig`):

1. open ``[corpus]``, split it with ``test_glob`` (the test split is only scored at the end), keep at most
   ``max_utterances`` training utterances, compute/cache their features (:class:`~torchlip.corpus.FeatureCache`);
2. hold out ``validation_fraction`` of the training utterances (seeded) for early stopping;
3. fit the input/output normalisation and the GV statistics on the remaining (fitting) utterances;
4. train with Adam and gradient clipping on length-bucketed batches (:class:`LengthBucketSampler`) for up to
   ``epochs`` epochs; stop after ``patience`` epochs without a validation improvement and keep the best weights;
5. after every epoch write the checkpoint ``.OUT.checkpoint/state.safetensors`` beside the model directory
   (the HMM trainer's convention) atomically: weights, best weights, Adam state, the torch RNG state and the
   epoch as plain tensors, the rest as JSON metadata. ``resume=True`` continues from it and ends with the
   same model as an uninterrupted run;
6. score the test split (RMSE and correlation per motion feature), write the model directory ``OUT``
   (``model.json`` + ``model.safetensors``) atomically and remove the checkpoint: the model directory only
   appears once training has finished.

The same seed gives the same weights (shuffling uses generators seeded from ``seed`` and the epoch; the global
torch RNG, used by dropout and initialisation, is seeded at the start and restored for the caller).

Under ``torchrun`` (:mod:`torchlip.distributed`) the model is wrapped in ``DistributedDataParallel`` (gloo) and
every batch of the one-process sampler is dealt out to the processes (utterance ``i`` of the batch to process
``i mod N``; ``torch.utils.data.DistributedSampler`` deals the whole data set instead, which would change the
batches). Each process's loss is weighted by its share of the batch's valid frames, so the averaged gradient
is the one-process batch gradient (exactly so for the frame-averaged losses: MGE, MSE, the trajectory
likelihood; ``correlation_weight`` is averaged per process) and the processes take the steps of one process,
to rounding. The validation sums are added over the processes; process 0 decides on the best epoch and on
early stopping and broadcasts it, writes the checkpoints (every process's RNG state in it; a run is resumed
with as many processes as it had) and the model.
"""

from __future__ import annotations

import json
import math
import shutil
import time
from pathlib import Path
from typing import Callable, Iterator, List, Optional, Sequence

import torch
from torch import Tensor, nn

from torchlip import distributed as TD
from torchlip.corpus.frames import frame_items
from torchlip.features.lips import lip_calibration
from torchlip.nn.model import NeuralLipModel
from torchlip.nn.synthesizer import NeuralLipSynthesizer
from torchlip.runtime import torch_threads

__all__ = ["train_neural", "LengthBucketSampler", "collate", "time_warp", "fit_normalization", "checkpoint_path"]
# Keys of [neural] that may differ when a run is resumed (they do not change what one epoch computes).
_RESUMABLE = ("epochs", "patience", "progress", "threads")


# ---------------------------------------------------------------------------------------------------------
# Data


def time_warp(item: dict, factor: float) -> dict:
    """An utterance item resampled in time by ``factor`` (``T' = round(T · factor)`` frames, speech as if spoken
    ``1 / factor`` times as fast): frame ``t'`` reads the original at ``s = t' (T - 1) / (T' - 1)``, linearly
    interpolated for the continuous streams (speech, lf0, y), the nearer frame for the voicing flags, and valid
    only where every frame it reads (with a non-zero weight) is. The Δ / Δ² columns are interpolated as they are (not rescaled)."""
    T = item["speech"].shape[0]
    Tn = max(2, int(round(T * factor)))
    if T < 2 or Tn == T:
        return item
    pos = torch.linspace(0, T - 1, Tn)
    lo = pos.floor().long().clamp(max=T - 2)
    frac = (pos - lo)[:, None]

    def lerp(x):
        return (x[lo] * (1 - frac) + x[lo + 1] * frac).to(x.dtype)

    near = torch.where(frac[:, 0] < 0.5, lo, lo + 1)
    return {**item, "speech": lerp(item["speech"]), "lf0": lerp(item["lf0"]), "y": lerp(item["y"]),
            "voiced": item["voiced"][near], "valid": item["valid"][lo] & (item["valid"][lo + 1] | (frac[:, 0] == 0))}


def collate(items: List[dict]) -> dict:
    """Pad a list of utterance items to ``(B, T_max, ...)``; ``lengths (B,)`` int64."""
    pad = nn.utils.rnn.pad_sequence
    return {
        "ids": [it["id"] for it in items],
        "lengths": torch.tensor([it["speech"].shape[0] for it in items], dtype=torch.int64),
        **{k: pad([it[k] for it in items], batch_first=True) for k in ("speech", "lf0", "voiced", "y", "valid")},
    }


class LengthBucketSampler(torch.utils.data.Sampler):
    """Batches of similar length: utterances sorted by length are cut into ``buckets`` contiguous buckets; each
    epoch every bucket is shuffled and cut into batches of ``batch_size``, and all batches are shuffled.

    The shuffles use a generator seeded with ``(seed, epoch)`` (:meth:`set_epoch`), so an epoch's batches do
    not depend on anything that happened before it.
    """

    def __init__(self, lengths: Sequence[int], batch_size: int, buckets: int, seed: int):
        self.lengths = torch.as_tensor(list(lengths), dtype=torch.int64)
        self.batch_size = int(batch_size)
        self.buckets = max(1, min(int(buckets), len(self.lengths)))
        self.seed = int(seed)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __iter__(self) -> Iterator[list]:
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
        order = torch.sort(self.lengths, stable=True).indices
        batches = []
        for bucket in torch.tensor_split(order, self.buckets):
            bucket = bucket[torch.randperm(len(bucket), generator=g)]
            batches += [b.tolist() for b in torch.split(bucket, self.batch_size)]
        perm = torch.randperm(len(batches), generator=g).tolist()
        return iter([batches[i] for i in perm])

    def __len__(self) -> int:
        return sum(math.ceil(len(b) / self.batch_size) for b in torch.tensor_split(torch.arange(len(self.lengths)), self.buckets))


@torch.no_grad()
def fit_normalization(model: NeuralLipModel, items: List[dict]) -> None:
    """Set the model's input/output statistics and GV statistics from training items (float64 sums).

    Speech: all frames; log-F0: voiced frames per dimension; lip columns: frames with valid lip data.
    Standard deviations are floored at ``1e-5`` (constant columns).
    """
    def moments(x: Tensor, m: Tensor):
        x, m = x.double(), m.double()
        n = m.sum(0).clamp_min(1.0)
        mean = (x * m).sum(0) / n
        var = (((x - mean) ** 2) * m).sum(0) / n
        return torch.where(m.sum(0) > 0, mean, torch.zeros_like(mean)), torch.where(
            m.sum(0) > 1, var.sqrt(), torch.ones_like(var)).clamp_min(1e-5)

    sp = torch.cat([it["speech"] for it in items])
    f0 = torch.cat([it["lf0"] for it in items])
    vo = torch.cat([it["voiced"] for it in items])
    y = torch.cat([it["y"] for it in items])
    va = torch.cat([it["valid"] for it in items])
    m_sp, s_sp = moments(sp, torch.ones_like(sp))
    m_f0, s_f0 = moments(f0, vo.to(f0.dtype))
    m_y, s_y = moments(y, va[:, None].expand_as(y).to(y.dtype))
    model.in_mean.copy_(torch.cat([m_sp, m_f0]))
    model.in_std.copy_(torch.cat([s_sp, s_f0]))
    model.out_mean.copy_(m_y)
    model.out_std.copy_(s_y)
    D = model.n_static
    model.fit_gv([it["y"][it["valid"], :D] for it in items])


# ---------------------------------------------------------------------------------------------------------
# Evaluation


def _batches(items: List[dict], batch_size: int) -> Iterator[dict]:
    order = sorted(range(len(items)), key=lambda i: items[i]["speech"].shape[0])
    for s in range(0, len(order), batch_size):
        yield collate([items[i] for i in order[s: s + batch_size]])


@torch.no_grad()
def _validation_loss(model: NeuralLipModel, items: List[dict], batch_size: int, reduce=None) -> float:
    """The validation loss per valid frame; ``reduce``: ``items`` is this process's share, the sums are added."""
    if not items and reduce is None:
        return float("nan")
    model.eval()
    tot = n = 0.0
    for b in _batches(items, batch_size):
        loss = model.loss(b["speech"], b["lf0"], b["voiced"], b["lengths"], b["y"][..., : model.n_static], b["valid"])
        w = float(b["valid"].sum())
        tot, n = tot + float(loss) * w, n + w
    if reduce is not None:
        t = torch.tensor([tot, n], dtype=torch.float64)
        reduce([t])
        tot, n = float(t[0]), float(t[1])
        if n == 0:
            return float("nan")
    return tot / max(n, 1.0)


class _Loss(nn.Module):
    """``forward`` = the model's training loss: what ``DistributedDataParallel`` wraps (it syncs the gradients
    of what its ``forward`` computed)."""

    def __init__(self, model: NeuralLipModel):
        super().__init__()
        self.model = model

    def forward(self, *args):
        return self.model.loss(*args)


def _deal(batch: List[dict], part: int, parts: int):
    """This process's utterances of a batch (every ``parts``-th from ``part``) and its loss weight: ``parts``
    times its share of the batch's valid frames (``DistributedDataParallel`` averages over the processes). A
    process left without an utterance computes the first one with weight 0."""
    mine = batch[part::parts]
    total = sum(float(it["valid"].sum()) for it in batch)
    if not mine or total == 0:
        return batch[:1], 0.0
    return mine, parts * sum(float(it["valid"].sum()) for it in mine) / total


# ---------------------------------------------------------------------------------------------------------
# Checkpoints


def checkpoint_path(out_dir) -> Path:
    """``OUT.parent/.OUT.checkpoint/state.safetensors``: the checkpoint of a training into ``out_dir``."""
    from torchlip.io import checkpoint_dir

    return checkpoint_dir(out_dir) / "state.safetensors"


def _fingerprint(ncfg: NeuralConfig, fc, motion, train_ids, valid_ids) -> dict:
    d = {k: v for k, v in ncfg.to_dict().items() if k not in _RESUMABLE}
    return {"neural": d, "features": json.loads(fc.to_json()), "motion": list(motion),
            "train_ids": list(train_ids), "valid_ids": list(valid_ids)}


def _save_checkpoint(path: Path, model, opt, best_state, state: dict, rngs=None) -> None:
    from safetensors.torch import save_file

    from torchlip.io import atomic_path

    tensors = {f"model.{k}": v.detach().contiguous().clone() for k, v in model.state_dict().items()}
    if best_state is not None:
        tensors.update({f"best.{k}": v.contiguous().clone() for k, v in best_state.items()})
    osd = opt.state_dict()
    for i, st in osd["state"].items():
        for k, v in st.items():
            tensors[f"optim.{i}.{k}"] = torch.as_tensor(v).detach().contiguous().clone()
    rngs = rngs if rngs is not None else [torch.get_rng_state()]
    tensors["rng.torch"] = rngs[0].clone()
    for r, g in enumerate(rngs[1:], 1):  # under torchrun: every process's own RNG state
        tensors[f"rng.torch.{r}"] = g.clone()
    tensors["epoch"] = torch.tensor(state["epoch"], dtype=torch.int64)
    meta = dict(state, param_groups=osd["param_groups"])
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata={"state": json.dumps(meta)})


def _check_fingerprint(path: Path, old: dict, new: dict) -> None:
    if old == new:
        return
    diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
    on, nn_ = old.get("neural") or {}, new.get("neural") or {}
    diff_n = sorted(k for k in set(on) | set(nn_) if on.get(k) != nn_.get(k))
    raise ValueError(f"{path}: checkpoint of a different run (differs in {diff}"
                     + (f"; [neural] {diff_n}" if diff_n else "") + "); train without resume to start again")


def _load_checkpoint(path: Path, model, opt, fingerprint: dict, data: Optional[bytes] = None, part: int = 0):
    """Restore model, optimiser and RNG (process ``part``'s) from ``path`` (or its bytes ``data``, read by
    process 0 and broadcast); returns ``(best_state or None, state)``."""
    from safetensors.torch import load

    try:
        data = path.read_bytes() if data is None else data
        n = int.from_bytes(data[:8], "little")  # the safetensors header: its length, then JSON
        meta = json.loads((json.loads(data[8: 8 + n]).get("__metadata__") or {})["state"])
        tensors = load(data)
    except Exception as e:  # noqa: BLE001 - any damage means the checkpoint cannot be used
        raise ValueError(f"{path}: unreadable checkpoint ({e}); train without resume to start again") from None
    _check_fingerprint(path, meta.get("fingerprint") or {}, fingerprint)
    model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")}, strict=True)
    best = {k[5:]: v for k, v in tensors.items() if k.startswith("best.")} or None
    opt_state: dict = {}
    for k, v in tensors.items():
        if k.startswith("optim."):
            _, i, name = k.split(".", 2)
            opt_state.setdefault(int(i), {})[name] = v
    groups = meta.pop("param_groups")
    for g in groups:
        if "betas" in g:
            g["betas"] = tuple(g["betas"])
    opt.load_state_dict({"state": opt_state, "param_groups": groups})
    torch.set_rng_state(tensors["rng.torch" if part == 0 else f"rng.torch.{part}"])
    if int(tensors["epoch"]) != meta["epoch"]:
        raise ValueError(f"{path}: inconsistent checkpoint (epoch)")
    return best, meta


# ---------------------------------------------------------------------------------------------------------
# Training


def train_neural(cfg, out_dir, *, resume: bool = False, log: Callable[[str], None] = print, progress: bool = True,
                 splits=None, init: Optional[dict] = None) -> Path:
    """Train the neural lip model of ``cfg`` (a :class:`torchlip.config.Config`) into the model directory
    ``out_dir`` (see the module docstring); returns ``out_dir``. ``splits``: the corpus already screened
    (:func:`torchlip.corpus.screened_splits`); ``progress``: epoch bars (with ``[neural] progress``); ``init``:
    a trained model's state dict to start from, its normalisation and GV statistics kept (fine-tuning,
    :mod:`torchlip.adaptation`)."""
    from torchlip.corpus.screen import screened_splits
    from torchlip.evaluation.heldout import evaluate_split
    from torchlip.evaluation.report import to_json
    from torchlip.io import atomic_dir
    from torchlip.modeldir import model_meta
    from torchlip.progress import progress as progress_bar

    out_dir = Path(out_dir)
    reduce, part, parts = TD.reduce_hook(), TD.rank(), TD.world()
    if part != 0:  # process 0 logs for all
        log, progress = (lambda msg: None), False
    ncfg = cfg.kind_section("neural")
    ncfg.validate()
    motion = list(cfg.features.motion)
    splits = splits if splits is not None else screened_splits(cfg, log)
    fc = splits.feature_config
    items = frame_items(splits.train, motion)
    test_items = frame_items(splits.test, motion)

    n_val = 0
    if ncfg.validation_fraction > 0 and len(items) >= 2:
        n_val = min(len(items) - 1, max(1, round(ncfg.validation_fraction * len(items))))
    perm = torch.randperm(len(items), generator=torch.Generator().manual_seed(ncfg.seed)).tolist()
    val_set = set(perm[:n_val])
    fit_items = [it for i, it in enumerate(items) if i not in val_set]
    val_items = [it for i, it in enumerate(items) if i in val_set]
    fingerprint = _fingerprint(ncfg, fc, motion, [it["id"] for it in fit_items], [it["id"] for it in val_items])
    if parts > 1:
        fingerprint["processes"] = parts  # every process's RNG state is in the checkpoint

    ckpt = checkpoint_path(out_dir)
    D = len(motion)
    with torch.random.fork_rng(devices=[]), torch_threads(ncfg.threads):
        torch.manual_seed(ncfg.seed)
        model = NeuralLipModel(D, ncfg, fc.windows, fc.speech_dim, fc.lf0_dim)
        if init is not None:
            model.load_state_dict(init)
        else:
            fit_normalization(model, fit_items)
        opt = torch.optim.Adam(model.parameters(), lr=ncfg.learning_rate, weight_decay=ncfg.weight_decay)
        state = {"epoch": 0, "best_val": None, "best_epoch": 0, "bad_epochs": 0, "stopped": False, "history": [],
                 "fingerprint": fingerprint}
        best_state = None
        found = TD.broadcast_object(resume and ckpt.is_file())  # process 0's checkpoint, for every process
        if found:
            data = TD.broadcast_object(ckpt.read_bytes() if part == 0 else None) if parts > 1 else None
            best_state, state = _load_checkpoint(ckpt, model, opt, fingerprint, data, part)
            state["fingerprint"] = fingerprint
            log(f"resuming from {ckpt} after epoch {state['epoch']}")
        else:
            if resume:
                log(f"resume: no checkpoint at {ckpt}; starting from scratch")
            if ckpt.exists() and part == 0:
                ckpt.unlink()
        step = model.loss
        if parts > 1:
            from torch.nn.parallel import DistributedDataParallel

            step = DistributedDataParallel(_Loss(model))

        n_params = sum(p.numel() for p in model.parameters())
        log(f"model: {ncfg.encoder} x{ncfg.layers} ({ncfg.hidden}) -> {ncfg.head} head, loss "
            f"{'mse' if ncfg.head == 'regression' else ncfg.loss}, {n_params} parameters; "
            f"{len(fit_items)} training / {len(val_items)} validation utterances")

        sampler = LengthBucketSampler([it["speech"].shape[0] for it in fit_items], ncfg.batch_size, ncfg.buckets,
                                      ncfg.seed)
        warp_gen = torch.Generator()  # reseeded with (seed, epoch) every epoch, so that a resumed run draws the same

        def collate_warped(batch):  # the training batches only; validation and test see the speech as it is
            if ncfg.time_warp > 0:
                f = 1.0 + ncfg.time_warp * (2.0 * torch.rand(len(batch), generator=warp_gen) - 1.0)
                batch = [time_warp(it, float(fi)) for it, fi in zip(batch, f)]
            if parts == 1:
                return collate(batch)
            mine, weight = _deal(batch, part, parts)
            return {**collate(mine), "weight": weight}

        loader = torch.utils.data.DataLoader(fit_items, batch_sampler=sampler, collate_fn=collate_warped,
                                             num_workers=0, generator=torch.Generator().manual_seed(ncfg.seed))
        params = [p for p in model.parameters() if p.requires_grad]
        epoch = state["epoch"]
        while epoch < ncfg.epochs and not state["stopped"]:
            epoch += 1
            t0 = time.perf_counter()
            model.train()
            sampler.set_epoch(epoch)
            warp_gen.manual_seed(ncfg.seed * 1_000_003 + epoch)
            tot = n = 0.0
            bar = progress_bar(loader, desc=f"epoch {epoch}/{ncfg.epochs}", enabled=progress and ncfg.progress,
                               unit="batch", leave=False)
            for b in bar:
                opt.zero_grad(set_to_none=True)
                loss = step(b["speech"], b["lf0"], b["voiced"], b["lengths"], b["y"][..., :D], b["valid"])
                if not torch.isfinite(loss):
                    raise FloatingPointError(f"epoch {epoch}: the training loss is {float(loss)} "
                                             "(lower [neural] learning_rate or max_log_precision)")
                (loss if parts == 1 else loss * b["weight"]).backward()
                if ncfg.grad_clip > 0:
                    nn.utils.clip_grad_norm_(params, ncfg.grad_clip)
                opt.step()
                w = float(b["valid"].sum()) if parts == 1 or b["weight"] else 0.0
                tot, n = tot + float(loss.detach()) * w, n + w
                bar.set_postfix(loss=f"{float(loss.detach()):.4f}")
            if reduce is not None:
                t = torch.tensor([tot, n], dtype=torch.float64)
                reduce([t])
                tot, n = float(t[0]), float(t[1])
            train_loss = tot / max(n, 1.0)
            val_loss = _validation_loss(model, val_items[part::parts], ncfg.batch_size, reduce) \
                if reduce is not None and val_items else _validation_loss(model, val_items, ncfg.batch_size)
            mark = ""
            if val_items and part == 0:  # process 0 decides; the decision is broadcast below
                if state["best_val"] is None or val_loss < state["best_val"]:
                    state.update(best_val=val_loss, best_epoch=epoch, bad_epochs=0)
                else:
                    state["bad_epochs"] += 1
                    if ncfg.patience and state["bad_epochs"] >= ncfg.patience:
                        state["stopped"] = True
            if parts > 1:
                state = TD.broadcast_object(state)
            if val_items and state["best_epoch"] == epoch:
                best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
                mark = " *"
            secs = time.perf_counter() - t0
            state["epoch"] = epoch
            state["history"].append({"epoch": epoch, "train": train_loss, "valid": None if math.isnan(val_loss) else val_loss,
                                     "seconds": round(secs, 3)})
            rngs = None
            if parts > 1:
                import torch.distributed as dist

                rngs = [None] * parts
                dist.all_gather_object(rngs, torch.get_rng_state())
            if part == 0:
                _save_checkpoint(ckpt, model, opt, best_state, state, rngs)
            log(f"epoch {epoch}/{ncfg.epochs}  train {train_loss:.4f}  valid {val_loss:.4f}  {secs:.1f}s{mark}"
                + (f"  (early stop: no improvement for {ncfg.patience} epochs)" if state["stopped"] else ""))

        if best_state is not None:
            model.load_state_dict(best_state)
        model.eval()
        lip_names = motion
        frame_rate = 1.0 / fc.frame_shift
        synth = NeuralLipSynthesizer(model, fc, lip_names, frame_rate)
        if part != 0:  # process 0 scores the test split and writes the model
            TD.barrier()
            return out_dir
        metrics = evaluate_split(synth, test_items, ncfg.batch_size)

    key = "opening" if "opening" in lip_names else lip_names[0]
    if metrics:
        m = {"rmse": metrics["rmse"][key], "r": metrics["correlation"][key],
             "r_utterance": metrics["per_utterance_mean"]["correlation"][key]}
        log(f"held-out test split ({metrics['n_utterances']} utterances, {metrics['n_valid_frames']} frames): {key} RMSE "
            f"{m['rmse']:.3f}, r {m['r']:.3f} (pooled; mean per utterance {m['r_utterance']:.3f})"
            + "".join(f"; {k} RMSE {metrics['rmse'][k]:.3f}, r {metrics['correlation'][k]:.3f}" for k in lip_names
                      if k != key)
            + f"; closure score {metrics['closure_score']:.1f} (F1 {100 * metrics['closure_f1']:.1f})")
    else:
        log("held-out test split: no utterance with lip motion to score")

    synth.meta = model_meta(
        "neural", cfg, features=json.loads(fc.to_json()), lip_names=lip_names, frame_rate=frame_rate,
        corpus=splits.record(), screening=splits.screening,
        training={"epochs": state["epoch"], "best_epoch": state["best_epoch"], "best_valid": state["best_val"],
                  "early_stopped": state["stopped"], "fit_ids": fingerprint["train_ids"],
                  "valid_ids": fingerprint["valid_ids"], "history": state["history"],
                  "seconds": round(sum(h["seconds"] for h in state["history"]), 2)},
        metrics={"test": to_json(metrics)},
        lip_calibration=lip_calibration([it["y"][it["valid"], :D] for it in fit_items], motion),
        n_static=D, input_dim=fc.speech_dim + 2 * fc.lf0_dim)
    with atomic_dir(out_dir) as tmp:
        synth.save(tmp)
    shutil.rmtree(ckpt.parent, ignore_errors=True)
    log(f"model written to {out_dir}")
    TD.barrier()
    return out_dir
