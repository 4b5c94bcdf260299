"""``[ensemble]``: an ensemble of frame-level lip models (read by :func:`torchlip.config.load_config`).

The members are trained from the same config file: member kind ``k`` uses the file's ``[k]`` section (``[joint]``,
``[neural]``) with ``[model] kind = k`` and, for its ``i``-th of ``seeds`` models, the section's ``seed + i``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from torchlip.config import Section
from torchlip.kinds import kinds

__all__ = ["EnsembleConfig", "member_kinds", "SPREAD"]


def member_kinds() -> list:
    """The kinds an ensemble may have as members: the registered frame-level kinds (one shared front end, no
    recognition) other than the ensemble itself."""
    return [k.name for k in kinds(frame_level=True) if k.name != "ensemble"]


SPREAD = ("members", "gv", "none")
DISTRIBUTE = ("members", "data")  # under torchrun: whole members per process, or every member data-parallel


@dataclass
class EnsembleConfig(Section):
    members: list = field(default_factory=lambda: ["joint", "neural"])  # member kinds, each trained `seeds` times
    seeds: int = 1  # models per member kind (seeds seed, seed + 1, ... of the kind's section)
    weights: list = field(default_factory=list)  # one per member kind, normalised (empty: equal); split over seeds
    spread: str = "members"  # "members": the fused trajectory's spread restored to the members'; "gv": scaled to the
    #                          training utterances' global variance (sqrt of the members' weighted GV means); "none": the mean
    workers: int = 0  # member models trained at once, each in its own process (0: one per available core; 1: in turn)
    # under torchrun: "members": each process trains whole member models (its share of them); "data": every
    # member is trained by all the processes together (the member kind's own distributed training)
    distribute: str = "members"

    def validate(self) -> None:
        def need(cond: bool, key: str, msg: str) -> None:
            if not cond:
                raise ValueError(f"{key} = {getattr(self, key)!r}: {msg}")

        allowed = member_kinds()
        need(bool(self.members) and all(isinstance(m, str) and m in allowed for m in self.members),
             "members", f"expected a non-empty list of {allowed}")
        need(len(set(self.members)) == len(self.members), "members", "a kind is named twice (use seeds for more models)")
        need(self.seeds >= 1, "seeds", "must be >= 1")
        need(not self.weights or len(self.weights) == len(self.members), "weights",
             f"expected one weight per member kind ({len(self.members)}) or none")
        need(all(isinstance(w, (int, float)) and not isinstance(w, bool) and w >= 0 for w in self.weights)
             and (not self.weights or sum(self.weights) > 0), "weights", "must be >= 0 with a positive sum")
        need(self.spread in SPREAD, "spread", f"expected one of {list(SPREAD)}")
        need(self.workers >= 0, "workers", "must be >= 0")
        need(self.distribute in DISTRIBUTE, "distribute", f"expected one of {list(DISTRIBUTE)}")

    def member_weights(self) -> list:
        """The normalised weight of every member model, kind by kind and seed by seed (``len(members) * seeds``)."""
        w = [float(x) for x in self.weights] if self.weights else [1.0] * len(self.members)
        total = sum(w)
        return [wk / total / self.seeds for wk in w for _ in range(self.seeds)]
