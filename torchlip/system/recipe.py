"""The training recipe of the HMM system, step by step as HTS runs it, with checkpoints and distributed EM.

Steps (each one logged; a checkpoint is written after every step and every EM iteration)::

    flat_start      HCompV: global mean/variance of every stream, variance floors
    init:i          HInit on the labelled unit segments: uniform segmentation, then segmental k-means
    embedded:i      HERest on whole utterances (context-independent units, all streams)
    cd_stats        clone to triphones: one E-step with the context-independent models gives every
                    context-dependent state's single-Gaussian statistics (the clones start identical)
    cluster         decision-tree clustering per stream and state position (MDL or likelihood-gain threshold)
    tied:i          HERest of the tied context-dependent models (transitions tied per centre unit)
    tied_mix:M:i    HHEd MU M + HERest, per stream up to [model] mixtures
    rec_mix:M:i     the recognition models' speech streams up to [model] recognition_mixtures
    lm              back-off unit bigram from the training labels
    refine:i        optional MGE / trajectory-likelihood refinement of the lip stream ([refine])

Every step is a call to the library: :func:`~torchlip.hmm.training.flat_start`,
:func:`~torchlip.hmm.training.hinit`, :func:`~torchlip.hmm.training.herest` (with the transitions tied per
centre unit for the tied models), :func:`~torchlip.hmm.training.clone_statistics`,
:func:`~torchlip.hmm.tree.build_tree` and :func:`~torchlip.hmm.training.update_pool` for the tied states,
:func:`~torchlip.hmm.training.split_mixtures`, :meth:`BigramLM.fit <torchlip.lm.BigramLM.fit>` and
:func:`~torchlip.system.refine.refine`; the :class:`Trainer` holds the data, the schedule, the log and the
checkpoints.

Distributed: under ``torchrun --nproc_per_node=N`` every process reads the same corpus and config, takes
every N-th training utterance for its E-steps, and the statistics are summed by the library's ``reduce``
hook (:func:`~torchlip.distributed.all_reduce`, gloo) before each M-step, so every process holds the same
model; process 0 writes checkpoints and the model.

Resume: the checkpoint folder ``.<model dir name>.checkpoint`` beside the model directory holds the system
after the last finished step plus the list of finished steps; ``resume=True`` loads it and runs the rest.
Every step is a deterministic function of the data and the system before it, so a resumed run ends with
the same model as an uninterrupted one.
"""

from __future__ import annotations

import json
import math
import shutil
import time
from pathlib import Path
from typing import Callable, Dict, List, Optional

import torch
from torch import Tensor

from torchlip.config import Config
from torchlip.corpus.screen import screen_features
from torchlip.hmm import HMMSet, MultiStreamHMM
from torchlip.hmm.stats import StreamStats
from torchlip.distributed import Reduce, all_reduce
from torchlip.hmm.training import (Reestimation, clone_statistics, flat_start, herest, hinit, split_mixtures,
                                   update_pool)
from torchlip.io import atomic_dir, checkpoint_dir
from torchlip.lm import BigramLM
from torchlip.modeldir import model_meta
from torchlip.features.lips import lip_calibration, motion_columns
from torchlip.corpus.labels import unit_frames
from torchlip.features.streams import MSD_STREAMS, STREAMS, make_streams, stream_dims
from torchlip.functional.gv import gv_statistics
from torchlip.corpus.labels import phone_units
from torchlip.system.data import Item, contexts, corpus_phone_set, make_batches, unit_names
from torchlip.system.hmm_system import HMMSystem, make_pool
from torchlip.system.refine import lip_alignment, refine

__all__ = ["Trainer", "TrainingError", "checkpoint_dir", "train_hmm"]


class TrainingError(ValueError):
    """The data or config cannot train a model (the message names the corpus/file and the problem)."""


def _dist():
    import torch.distributed as dist

    return dist if dist.is_available() and dist.is_initialized() else None


class Trainer:
    """Runs the recipe of the module docstring for a :class:`~torchlip.config.Config`.

    ``Trainer(cfg, model_dir, resume=False).run()`` → the model directory.

    ``corpus`` (a :class:`~torchlip.corpus.Corpus`) replaces the one ``[corpus] root`` names, and ``features``
    (``utterance -> UtteranceFeatures``) the feature cache: training from features in memory.
    """

    def __init__(self, cfg: Config, model_dir, *, resume: bool = False, log: Callable[[str], None] = print,
                 progress: bool = True, stop_after: Optional[str] = None, corpus=None,
                 features: Optional[Callable] = None):
        self.cfg = cfg
        self._corpus = corpus
        self._get_features = features
        self.model_dir = Path(model_dir)
        self.ckpt = checkpoint_dir(self.model_dir)
        self.resume = resume
        self._log = log
        self.progress = progress
        self.stop_after = stop_after
        dist = _dist()
        self.rank = dist.get_rank() if dist else 0
        self.world = dist.get_world_size() if dist else 1
        self.reduce: Optional[Reduce] = all_reduce if dist else None  # the library's all-reduce hook
        # the data (prepare)
        self.corpus = self.train_set = self.test_set = None  # Corpus: all, training split, held out
        self.feature_config = None  # FeatureConfig
        self.policy = None  # ScreenPolicy of [corpus]
        self.screening = None  # ScreenReport of the training split
        self.motion: List[str] = []  # lip feature names of the motion stream
        self.phone_set = ""
        self.units: List[str] = []  # unit inventory
        self.motion_units = None  # fitted MotionUnits ([units] inventory = "motion")
        self.items: List[Item] = []  # training utterances
        self.unit_ids: List[List[int]] = []  # unit ids per item
        self.local: List[int] = []  # this process's items
        self.batches: List[dict] = []  # this process's batches of the context-independent models
        self.gv: dict = {}  # global-variance statistics of the motion features
        self.calibration: dict = {}  # the speaker's closed / rest / open values of each motion feature (mm)
        self._segment_batches: Optional[List[dict]] = None  # HInit segments (this process's batches)
        self._segment_count = 0  # HInit segments over all processes
        # the model and the progress (checkpointed)
        self.system: Optional[HMMSystem] = None
        self.done: List[str] = []
        self.history: List[dict] = []
        self.cd_stats: Optional[dict] = None  # {"contexts": [(L, C, R)], "stats": {stream: {name: tensor}}}
        self.refine_alignment: Optional[Dict[int, Tensor]] = None  # item -> lip pool ids (not checkpointed)
        self.refine_state: Dict[str, Tensor] = {}  # the refinement's optimiser state
        self.timings: Dict[str, float] = {}
        self._t_start = time.perf_counter()
        self._prior_seconds = 0.0  # training time of interrupted runs

    # -- logging --------------------------------------------------------------------------------------------

    def log(self, msg: str) -> None:
        if self.rank == 0:
            self._log(msg)

    def _bar(self, it, desc: str, total=None):
        if not self.progress or self.rank != 0:
            return it
        from torchlip.progress import progress

        return progress(it, desc=desc, total=total, leave=False)

    # -- data -------------------------------------------------------------------------------------------------

    def prepare(self) -> None:
        """Open the corpus, compute (cached) features, derive the unit labels and batches."""
        from torchlip.corpus import FeatureCache, open_corpus
        from torchlip.corpus.base import CorpusError

        cfg = self.cfg
        t0 = time.perf_counter()
        try:
            corpus = self._corpus if self._corpus is not None else open_corpus(cfg.corpus.root, cfg.corpus.layout or None)
        except (CorpusError, FileNotFoundError) as e:
            raise TrainingError(f"[corpus] root = {cfg.corpus.root!r}: {e}; pass --data DIR or set [corpus] root") from None
        if cfg.corpus.test_glob:
            try:
                train, test = corpus.split(cfg.corpus.test_glob)
            except CorpusError as e:
                raise TrainingError(str(e)) from None
        else:
            train, test = corpus, corpus.select([])
        if cfg.corpus.max_utterances:
            train = train[: cfg.corpus.max_utterances]
        self.corpus, self.train_set, self.test_set = corpus, train, test
        fcfg = cfg.features.feature_config()
        self.feature_config = fcfg
        self.policy = cfg.corpus.screen_policy(fcfg.tolerance)
        get = self._get_features or FeatureCache(cfg.features.cache, fcfg).get
        mine = train[self.rank :: self.world] if self._get_features is None else []  # each process its share
        for u in self._bar(mine, "features"):
            try:
                get(u)
            except Exception:
                pass  # screened (and named) below, in one pass over every utterance
        dist = _dist()
        if dist is not None:
            dist.barrier()
        feats, report = screen_features(train, get, self.policy, split="train")
        self.screening = report
        motion = list(cfg.features.motion)
        if feats:
            cols = motion_columns(feats[0].lip_names, motion, str(corpus.root))
        self.motion = motion
        self.phone_set = corpus_phone_set(corpus.root, cfg.units.phone_set)
        self.units = unit_names(cfg.units.inventory, self.phone_set, cfg.units.silence, cfg.units.motion_units)
        index = {u: i for i, u in enumerate(self.units)}
        units = self._unit_segments(feats, report) if feats else []
        min_frames = -(-cfg.model.states // (cfg.model.max_skip + 1))  # frames through one unit's states
        items = []
        for f, segs in zip(feats, units):
            if segs is None:
                continue  # excluded by _unit_segments
            names = [s.label for s in segs]
            unknown = sorted(set(names) - set(index))
            files = [str(p) for p in train[f.id].files]
            if unknown:
                report.add(f.id, "exclude", f"units {unknown} are not in the {cfg.units.inventory} inventory", files)
                continue
            if f.n_frames < min_frames * len(names):
                report.add(f.id, "exclude", f"{f.n_frames} frames, too short for {len(names)} units of "
                                            f"{cfg.model.states} states ({min_frames * len(names)} frames)", files)
                continue
            streams = make_streams(f.speech, f.lf0, f.lf0_voiced, f.lips[:, cols], f.lips_valid)
            items.append(Item(f.id, streams, names, unit_frames(segs, f.n_frames, fcfg.frame_shift)))
        if report.findings:
            self.log(report.summary())
        try:
            report.require(self.policy, str(corpus.root))
        except CorpusError as e:
            raise TrainingError(str(e)) from None
        self.items = items
        D = len(motion)
        statics = [x[~torch.isnan(x).all(-1)] for x in (it.features["lips"][:, :D] for it in items)]
        gv_mean, gv_var = gv_statistics(statics)
        self.calibration = lip_calibration(statics, motion)
        self.gv = {"mean": gv_mean.tolist(), "precision": (1.0 / gv_var).tolist()}
        self.unit_ids = [[index[u] for u in it.units] for it in items]
        self.local = [i for i in range(len(items)) if i % self.world == self.rank]
        self.batches = self._batches(items, self.unit_ids)
        n_frames = sum(it.n_frames for it in items)
        self.log(f"corpus {corpus.name}: {len(items)} training utterances ({n_frames / 100:.0f} s), "
                 f"{len(test)} held out; {len(self.units)} units ({cfg.units.inventory}); "
                 f"features {time.perf_counter() - t0:.1f} s")

    def _unit_segments(self, feats, report) -> list:
        """Unit segments per utterance (``None`` for one excluded here, with the reason in ``report``)."""
        cfg = self.cfg
        if cfg.units.inventory == "motion":
            from torchlip.units import MotionUnits

            D = len(self.motion)
            cols = motion_columns(feats[0].lip_names, self.motion)[:D]
            xs = [f.lips[:, cols] for f in feats]
            vs = [f.lips_valid for f in feats]
            mu = MotionUnits(cfg.units.motion_units, seed=cfg.training.seed).fit(xs, vs)
            self.motion_units = mu
            return [mu.segments(x, v, self.feature_config.frame_shift) for x, v in zip(xs, vs)]
        out = []
        for f in self._bar(feats, f"labels ({cfg.units.labels})") if cfg.units.labels else feats:
            files = [str(p) for p in self.train_set[f.id].files]
            if not f.labels and cfg.units.labels:
                from torchlip.recognition.labelling import recognized_labels

                try:
                    f.labels = recognized_labels(self.train_set[f.id], cfg.units.labels, cfg.features.cache)
                    if self.phone_set != "arpabet":  # the corpus's labels are another set: the nearest of its phones
                        from torchlip.units import map_phone

                        f.labels = [s._replace(label=s.label if s.label == "sil" else map_phone(s.label, "arpabet", self.phone_set))
                                    for s in f.labels]
                except Exception as e:  # an unreadable file was screened already; anything else is named here
                    report.add(f.id, "exclude", f"{cfg.units.labels} could not label it ({e})", files)
                    out.append(None)
                    continue
            if not f.labels:
                report.add(f.id, "exclude", f"no phone labels (inventory {cfg.units.inventory} needs labelled data; "
                                            "[units] inventory = \"motion\" trains on unlabelled corpora)", files)
                out.append(None)
                continue
            try:
                out.append(phone_units(f.labels, cfg.units.inventory, self.phone_set, cfg.units.silence, source=f.id))
            except ValueError as e:
                report.add(f.id, "exclude", str(e).removeprefix(f"{f.id}: "), files)
                out.append(None)
        return out

    def _batches(self, items, unit_ids):
        """This process's share of the length-sorted batches of ``items``: every ``world``-th batch.

        Splitting at batch granularity means each batch is computed exactly as in a one-process run; only the
        (float64) order of summing the statistics differs between 1 and N processes.
        """
        return make_batches(items, unit_ids, self.cfg.training.batch_frames)[self.rank :: self.world]

    # -- model construction -----------------------------------------------------------------------------------

    def _new_system(self) -> HMMSystem:
        cfg = self.cfg
        U, E = len(self.units), cfg.model.states
        hs = HMMSet([E] * U, max_skip=cfg.model.max_skip, names=self.units)
        dims = stream_dims(len(self.motion), self.feature_config.speech_dim, len(self.feature_config.windows))
        streams = {s: make_pool(s, hs.num_states, 1, dims[s]) for s in STREAMS}
        model = MultiStreamHMM(hs, streams, stream_weights={"lips": cfg.training.lip_stream_weight})
        fc = self.feature_config
        meta = model_meta(
            "hmm", cfg, features=json.loads(fc.to_json()), lip_names=self.motion, frame_rate=1.0 / fc.frame_shift,
            corpus={"root": str(cfg.corpus.root), "layout": cfg.corpus.layout, "test_glob": list(cfg.corpus.test_glob),
                    "train_ids": [it.id for it in self.items], "test_ids": self.test_set.ids},
            screening={"train": self.screening.to_dict()}, lip_calibration=self.calibration,
            silence=cfg.units.silence, gv=self.gv, phone_set=self.phone_set)
        return HMMSystem(model, self.units, meta)

    # -- EM ---------------------------------------------------------------------------------------------------

    def _report(self, tag: str) -> Callable[[Reestimation], None]:
        """The ``report`` of a library re-estimation: history record and log line of step ``tag``."""
        def report(r: Reestimation) -> None:
            if r.num_sequences == 0:
                raise TrainingError(f"{tag}: no utterance could be aligned to its units (all {r.num_rejected} rejected)")
            rec = {"step": tag, "log_likelihood": r.log_likelihood, "streams": r.streams,
                   "utterances": r.num_sequences, "rejected": r.num_rejected}
            self.history.append(rec)
            streams = " ".join(f"{k}={v:.3f}" for k, v in r.streams.items())
            self.log(f"  {tag:<14} log p(O)/frame {rec['log_likelihood']:9.3f}   per stream: {streams}"
                     + (f"   ({rec['rejected']} rejected)" if rec["rejected"] else ""))
        return report

    def _herest(self, tag: str, model: MultiStreamHMM, batches, *, tie: Optional[Tensor] = None) -> None:
        herest(model, self._bar(batches, tag), 1, reduce=self.reduce, tie=tie, report=self._report(tag))

    # -- steps ------------------------------------------------------------------------------------------------

    def _flat_start(self) -> None:
        # one batch per utterance: the global sums run utterance by utterance
        batches = [{"features": {s: x[None] for s, x in self.items[i].features.items()}} for i in self.local]
        try:
            flat_start(self.system.recognizer, batches, floor_fraction=self.cfg.training.variance_floor,
                       reduce=self.reduce)
        except ValueError as e:
            raise TrainingError(f"flat_start: {e} in the training data") from None
        self.log(f"  flat_start     {len(self.items)} utterances, variance floor {self.cfg.training.variance_floor} x global")

    def _segments(self):
        """HInit segments: every labelled unit segment with at least as many frames as states."""
        if self._segment_batches is not None:
            return self._segment_batches
        E = self.cfg.model.states
        seg_items, seg_units = [], []
        for i in range(len(self.items)):
            it = self.items[i]
            for (a, b), u in zip(it.spans, self.unit_ids[i]):
                if b - a >= E:
                    seg_items.append(Item(f"{it.id}:{a}", {s: x[a:b] for s, x in it.features.items()}))
                    seg_units.append([u])
        self._segment_count = len(seg_items)  # over all processes (every process sees every item)
        self._segment_batches = self._batches(seg_items, seg_units)
        return self._segment_batches

    def _init_iteration(self, i: int) -> None:
        """HInit round ``i``: 0 the uniform segmentation, then one segmental k-means round each."""
        segments = self._segments()
        if self._segment_count == 0:
            # no unit segment has as many frames as states (fast speech, coarse labels): HInit has nothing to
            # start from, so every unit keeps the flat start and embedded training starts from it (HTK's
            # flat-start recipe: HCompV, then HERest), as a single unit without a long segment always did
            self.log(f"  init:{i:<9} skipped: no unit segment has {self.cfg.model.states} frames (flat start kept)")
            return
        hinit(self.system.recognizer, self._bar(segments, f"init:{i}"), 0 if i == 0 else 1, uniform=i == 0,
              reduce=self.reduce, report=self._report(f"init:{i}"))

    def _cd_contexts(self):
        boundary = self.cfg.units.silence or "#"
        if self.cfg.units.context == "none":
            per_item = [[(u, u, u) for u in it.units] for it in self.items]  # context-free: one "context" per unit
        else:
            per_item = [contexts(it.units, boundary) for it in self.items]
        distinct = sorted({c for cs in per_item for c in cs})
        index = {c: k for k, c in enumerate(distinct)}
        return distinct, [[index[c] for c in cs] for cs in per_item]

    def _cd_stats(self) -> None:
        """Statistics of every context-dependent state from the context-independent models' posteriors."""
        distinct, cd_ids = self._cd_contexts()
        clones = self._batches(self.items, cd_ids)  # the same batches, with context ids as units
        batches = [dict(b, clones=c["units"]) for b, c in zip(self.batches, clones)]
        stats = clone_statistics(self.system.recognizer, self._bar(batches, "cd_stats"), len(distinct),
                                 reduce=self.reduce)
        self.cd_stats = {"contexts": distinct, "stats": {s: _stats_dict(st) for s, st in stats.items()}}
        occ = stats["speech"].occupancy.reshape(len(distinct), self.cfg.model.states).sum(1)
        self.log(f"  cd_stats       {len(distinct)} distinct contexts; median occupancy {float(occ.median()):.1f} frames")

    def _questions(self):
        from torchlip.hmm.tree import articulatory_questions
        from torchlip.units import get_inventory

        cfg = self.cfg
        if cfg.units.inventory == "motion":
            # data-driven units have no articulatory features: ask about their mouth opening instead, with
            # nested groups "the k most closed units" (mean static opening of the frames of each unit)
            total = torch.zeros(len(self.units), dtype=torch.float64)
            count = torch.zeros(len(self.units), dtype=torch.float64)
            for it, ids in zip(self.items, self.unit_ids):
                x = it.features["lips"][:, 0].double()
                for (a, b), u in zip(it.spans, ids):
                    seg = x[a:b]
                    seg = seg[~torch.isnan(seg)]
                    total[u] += seg.sum()
                    count[u] += seg.numel()
            order = torch.argsort(total / count.clamp(min=1)).tolist()
            groups = {f"Closest_{k}": [self.units[i] for i in order[:k]] for k in range(2, len(order) - 1)}
            return articulatory_questions(None, None, silence=cfg.units.silence, units=self.units, groups=groups)
        inv = get_inventory(cfg.units.inventory, self.phone_set)
        return articulatory_questions(inv, self.phone_set, silence=cfg.units.silence, units=self.units)

    def _cluster(self) -> None:
        from torchlip.hmm.tree import ClusterStats, build_tree

        cfg, E = self.cfg, self.cfg.model.states
        rec = self.system.recognizer
        ctxs = [tuple(c) for c in self.cd_stats["contexts"]]
        C = len(ctxs)
        questions = self._questions()
        trees, pools, offsets = {}, {}, {}
        summary = []
        for s in STREAMS:
            a = self.cd_stats["stats"][s]
            floor = rec.streams[s].variance_floor.double()
            ts, leaf_stats, offs, off = [], [], [], 0
            for p in range(E):
                sel = torch.arange(C) * E + p
                st = ClusterStats(a["occupancy"][sel], a["first"][sel], a["second"][sel],
                                  a["space"][sel] if "space" in a else None)
                tree = build_tree(st, ctxs, questions, criterion=cfg.clustering.criterion,
                                  mdl_factor=cfg.clustering.mdl_factor, threshold=cfg.clustering.threshold,
                                  min_occupancy=cfg.clustering.min_occupancy, variance_floor=floor)
                ts.append(tree)
                # a leaf without data (occupancy under the M-step's minimum 1e-3, e.g. [clustering]
                # min_occupancy = 0 splitting off contexts whose frames are all missing in this stream) takes
                # its nearest ancestor's statistics, so that the M-step below gives it that node's Gaussian
                leaf_stats.append(tree.leaf_stats(st, ctxs, min_occupancy=1e-3))
                offs.append(off)
                off += tree.num_leaves
            # the tied states' Gaussians: the M-step of the pooled statistics of every leaf
            pool = make_pool(s, off, 1, rec.streams[s].dim)
            with torch.no_grad():
                pool.variance_floor.copy_(rec.streams[s].variance_floor)
            leaves = [torch.cat(t) for t in zip(*((ls.occupancy, ls.first, ls.second) for ls in leaf_stats))]
            space = torch.cat([ls.space for ls in leaf_stats]) if pool.kind == "msd" else None
            update_pool(pool, StreamStats(leaves[0][:, None], leaves[1][:, None], leaves[2][:, None], space), update="mvw")
            trees[s], pools[s], offsets[s] = ts, pool, offs
            summary.append(f"{s}={off}")
        sysm = self.system
        sysm.trees, sysm.pools = trees, pools
        sysm.meta["pool_offsets"] = offsets
        U, K = len(self.units), rec.hmm_set.band_width
        sysm.cd_log_transitions = rec.hmm_set.log_transitions.detach().clone().reshape(U, E, K)
        sysm.cd_log_entry = rec.hmm_set.log_entry.detach().clone().reshape(U, E)
        self.log(f"  cluster        {C * E} context-dependent states -> tied states per stream: {' '.join(summary)} "
                 f"({len(questions)} questions, {cfg.clustering.criterion})")

    def _cd_training_model(self):
        distinct, cd_ids = self._cd_contexts()
        model = self.system.cd_model(distinct)
        E = self.cfg.model.states
        centre = torch.tensor([self.system.unit_index(c[1]) for c in distinct])
        tie = (centre[:, None] * E + torch.arange(E)[None, :]).reshape(-1)
        batches = self._batches(self.items, cd_ids)
        return model, distinct, tie, batches

    def _tied_iteration(self, tag: str, split: Optional[Dict[str, int]] = None) -> None:
        model, distinct, tie, batches = self._cd_training_model()
        if split:
            for s, m in split.items():
                split_mixtures(model.streams[s], m)
        model.set_stream_weights(lips=self.cfg.training.lip_stream_weight)
        self._herest(tag, model, batches, tie=tie)
        self.system.store_cd_transitions(model, distinct)

    def _rec_iteration(self, tag: str, split: Optional[Dict[str, int]] = None) -> None:
        model = self.system.recognizer
        if split:
            for s, m in split.items():
                split_mixtures(model.streams[s], m)
        self._herest(tag, model, self.batches)

    def _lm(self) -> None:
        r = self.cfg.recognition
        seqs = [it.units for it in self.items]
        self.system.lm = BigramLM.fit(seqs, discount=None if r.discount < 0 else r.discount, vocabulary=self.units)
        n = sum(len(s) + 1 for s in seqs)
        ll = sum(self.system.lm.score(s) for s in seqs)
        self.log(f"  lm             bigram over {len(self.units)} units from {len(seqs)} utterances; "
                 f"training perplexity {math.exp(-ll / n):.2f}")

    def _refine_align(self) -> None:
        distinct, cd_ids = self._cd_contexts()
        batches = self._batches(self.items, cd_ids)
        self.refine_alignment = lip_alignment(self.system.cd_model(distinct), self._bar(batches, "refine_align"))
        self.log(f"  refine_align   {len(self.refine_alignment)} utterances aligned (speech streams only)")

    def _refine_iteration(self, i: int) -> None:
        cfg = self.cfg.refine
        if self.refine_alignment is None:  # resumed after the alignment step: the same alignment again
            self._refine_align()
        pool = self.system.pools["lips"]
        order = sorted(self.refine_alignment)
        D = len(self.motion)
        scale = (pool.variance_floor.double() / self.cfg.training.variance_floor).sqrt()  # global std (3D,)
        try:
            (value,), self.refine_state = refine(
                pool, [self.refine_alignment[k] for k in order], [self.items[k].features["lips"][:, :D] for k in order],
                self.feature_config.windows, cfg, reduce=self.reduce, scale=scale, state=self.refine_state)
        except ValueError as e:
            raise TrainingError(str(e)) from None
        label = "generation error/frame (mm^2)" if cfg.method == "mge" else "-log p(c)/frame"
        self.history.append({"step": f"refine:{i}", "objective": value, "method": cfg.method})
        self.log(f"  refine:{i:<7} {cfg.method}: {label} {value:.4f} (before this step)")

    # -- schedule ---------------------------------------------------------------------------------------------

    def _schedule(self) -> List[tuple]:
        cfg = self.cfg
        steps = [("flat_start", self._flat_start)]
        steps += [(f"init:{i}", (lambda i=i: self._init_iteration(i))) for i in range(cfg.training.init_iterations + 1)]
        steps += [(f"embedded:{i}", (lambda i=i: self._rec_iteration(f"embedded:{i}")))
                  for i in range(cfg.training.embedded_iterations)]
        steps += [("cd_stats", self._cd_stats), ("cluster", self._cluster)]
        steps += [(f"tied:{i}", (lambda i=i: self._tied_iteration(f"tied:{i}"))) for i in range(cfg.training.tied_iterations)]
        steps += self._mixup_steps("tied_mix", cfg.model.mixtures, self._tied_iteration)
        steps += self._mixup_steps("rec_mix", cfg.model.recognition_mixtures, self._rec_iteration)
        steps += [("lm", self._lm)]
        if cfg.refine.method != "none":
            steps += [("refine_align", self._refine_align)]
            steps += [(f"refine:{i}", (lambda i=i: self._refine_iteration(i))) for i in range(cfg.refine.iterations)]
        return steps

    def _mixup_steps(self, prefix: str, targets: Dict[str, int], fn) -> List[tuple]:
        steps = []
        m = 1
        top = max(targets.values()) if targets else 1
        while m < top:
            m = min(2 * m, top)
            split = {s: min(m, t) for s, t in targets.items() if t > 1}
            split = {s2: split[s] for s in split for s2 in ([s] if s != "lf0" else list(MSD_STREAMS))}
            iters = max(1, self.cfg.training.mixup_iterations)
            for i in range(iters):
                tag = f"{prefix}:{m}:{i}"
                steps.append((tag, (lambda tag=tag, sp=(split if i == 0 else None): fn(tag, sp))))
        return steps

    # -- checkpoints ------------------------------------------------------------------------------------------

    def _save_checkpoint(self) -> None:
        if self.rank != 0:
            return
        from safetensors.torch import save_file

        with atomic_dir(self.ckpt) as tmp:
            self.system.write(tmp, readable=False)
            prog = {"done": self.done, "history": self.history, "config": self.cfg.to_dict(),
                    "seconds": self._seconds()}
            if self.cd_stats is not None:
                prog["cd_contexts"] = [list(c) for c in self.cd_stats["contexts"]]
                save_file({f"{s}.{k}": v.contiguous() for s, a in self.cd_stats["stats"].items() for k, v in a.items()},
                          str(tmp / "cd_stats.safetensors"))
            if self.refine_state:
                save_file({k: v.contiguous() for k, v in self.refine_state.items()}, str(tmp / "refine_state.safetensors"))
            (tmp / "progress.json").write_text(json.dumps(prog))

    def _load_checkpoint(self) -> bool:
        from safetensors.torch import load_file

        prog_path = self.ckpt / "progress.json"
        if not prog_path.is_file():
            return False
        prog = json.loads(prog_path.read_text())
        if prog.get("config") != self.cfg.to_dict():
            raise TrainingError(f"{self.ckpt}: the checkpoint was made with a different config; "
                                "remove it or train without --resume")
        meta = json.loads((self.ckpt / "model.json").read_text())
        self.system = HMMSystem.load(self.ckpt, meta)
        self.done = list(prog["done"])
        self._prior_seconds = float(prog.get("seconds", 0.0))
        self.history = list(prog["history"])
        if "cd_contexts" in prog:
            t = load_file(str(self.ckpt / "cd_stats.safetensors"))
            stats = {}
            for k, v in t.items():
                s, _, name = k.partition(".")
                stats.setdefault(s, {})[name] = v
            self.cd_stats = {"contexts": [tuple(c) for c in prog["cd_contexts"]], "stats": stats}
        if (self.ckpt / "refine_state.safetensors").exists():
            self.refine_state = load_file(str(self.ckpt / "refine_state.safetensors"))
        return True

    # -- run --------------------------------------------------------------------------------------------------

    def _seconds(self) -> float:
        """Training time so far, summed over interrupted runs."""
        return round(self._prior_seconds + time.perf_counter() - self._t_start, 1)

    def run(self) -> Path:
        t_start = self._t_start = time.perf_counter()
        self.prepare()
        resumed = False
        if self.resume:
            resumed = self._load_checkpoint()
            if resumed:
                self.log(f"resuming from {self.ckpt} after {len(self.done)} steps (last: {self.done[-1] if self.done else '-'})")
            else:
                self.log(f"no checkpoint at {self.ckpt}; starting from the beginning")
        elif self.ckpt.exists() and self.rank == 0:
            self.log(f"note: replacing the old checkpoint {self.ckpt} (pass --resume to continue it)")
        if not resumed:
            self.system = self._new_system()
        for tag, fn in self._schedule():
            if tag in self.done:
                continue
            t0 = time.perf_counter()
            fn()
            self.timings[tag] = time.perf_counter() - t0
            self.done.append(tag)
            self._save_checkpoint()
            if self.stop_after and tag == self.stop_after:
                self.log(f"stopped after {tag} (checkpoint kept)")
                return self.ckpt
        self.system.meta["training"] = {"history": self.history, "steps": self.done,
                                        "processes": self.world,
                                        "seconds": self._seconds(), "step_seconds": {k: round(v, 2) for k, v in self.timings.items()}}
        if self.rank == 0:
            self.system.save(self.model_dir)
            shutil.rmtree(self.ckpt, ignore_errors=True)
        dist = _dist()
        if dist is not None:
            dist.barrier()
        self.log(f"model written to {self.model_dir} ({time.perf_counter() - t_start:.0f} s)")
        return self.model_dir


def _stats_dict(st) -> Dict[str, Tensor]:
    """:class:`~torchlip.hmm.tree.ClusterStats` as the checkpoint's ``name -> tensor``."""
    d = {"occupancy": st.occupancy, "first": st.first, "second": st.second}
    if st.space is not None:
        d["space"] = st.space
    return d


def train_hmm(cfg: Config, out_dir, *, resume: bool = False, log: Callable[[str], None] = print,
              progress: bool = True, splits=None) -> Path:
    """The ``hmm`` kind's trainer (:mod:`torchlip.kinds`): :class:`Trainer` ``(cfg, out_dir).run()``. ``splits`` is
    not used: the recipe screens its utterances itself, labels included (:meth:`Trainer.prepare`), and splits
    the training utterances over the ``torchrun`` processes."""
    return Trainer(cfg, out_dir, resume=resume, log=log, progress=progress).run()
