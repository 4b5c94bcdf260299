"""Phone-set maps: a phone of one set → the phone of another set that the lips treat alike.

A recogniser of one language (pocketsphinx's en-us model: ARPAbet) drives a model trained on another phone
set (the built-in VocalTractLab corpus: German SAMPA). :func:`map_phone` picks, for a source phone, the target
phone nearest in the articulatory features of :mod:`torchlip.units.phones`, with the lips weighted first:

* a consonant keeps its lip configuration before anything else — bilabials stay bilabial (closed),
  labiodentals labiodental, and rounding (protrusion) is kept;
* then place, manner and voicing (consonants), or rounding, height, backness and the diphthong's offglide
  (vowels);
* kind (vowel / consonant) is kept, except where a table entry says otherwise.

:data:`PHONE_MAPS` overrides the nearest-feature rule where the languages' phonologies disagree and the
features cannot tell (English w has no German counterpart: the rounded short vowel U gives its protrusion;
dental TH / DH become the alveolar fricative / stop; tense vowels take the long vowel). Silence maps to
silence.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Union

from torchlip.units.phones import Phone, PhoneSet, get_phone_set

__all__ = ["PHONE_MAPS", "map_phone", "phone_distance"]

# (source set, target set) -> {canonical source phone: target phone}: where the feature rule is not enough
PHONE_MAPS = {
    ("arpabet", "sampa-de"): {
        "W": "U", "TH": "s", "DH": "d", "ER": "6", "R": "R", "AE": "a", "AA": "a:",
        # English tense vowels: the German long vowel (the features tie with the short one)
        "IY": "i:", "UW": "u:", "EY": "e:", "OW": "o:",
    },
    ("mocha", "arpabet"): {"ii": "IY", "uu": "UW", "ou": "OW", "@@": "ER", "i@": "IY", "u@": "UW"},
}

_HEIGHT = {"high": 0, "mid": 1, "low": 2}
_BACK = {"front": 0, "central": 1, "back": 2}
_LABIAL = {"bilabial": "closed", "labiodental": "teeth", "labial-velar": "round"}


def phone_distance(a: Phone, b: Phone) -> float:
    """A lip-first articulatory distance between two phones (0 for equal features); see the module docstring."""
    if a.is_silence or b.is_silence:
        return 0.0 if a.is_silence == b.is_silence else 100.0
    if a.is_vowel != b.is_vowel:
        return 50.0
    if a.is_vowel:
        d = 3.0 * (a.rounded != b.rounded)
        d += abs(_HEIGHT[a.height] - _HEIGHT[b.height]) + abs(_BACK[a.backness] - _BACK[b.backness])
        d += 1.0 * (a.diphthong != b.diphthong) + 0.5 * (a.offglide != b.offglide) + 0.5 * (a.rhotic != b.rhotic)
        return d
    d = 20.0 * (_LABIAL.get(a.place) != _LABIAL.get(b.place)) + 2.0 * (a.rounded != b.rounded)
    d += 2.0 * (a.place != b.place) + 1.0 * (a.manner != b.manner) + 0.25 * (a.voiced != b.voiced)
    return d


@lru_cache(maxsize=None)
def _map(source: str, target: str, name: str) -> str:
    src, tgt = get_phone_set(source), get_phone_set(target)
    table = PHONE_MAPS.get((src.name, tgt.name), {})
    if name in table:
        return tgt.normalize(table[name])
    if src.name == tgt.name:
        return name
    p = src.phones[name]
    if p.is_silence:
        return tgt.names("silence")[0]
    if name in tgt.phones and phone_distance(p, tgt.phones[name]) == 0:
        return name
    return min(tgt, key=lambda q: (phone_distance(p, q), q.name)).name


def map_phone(label: str, source: Union[str, PhoneSet], target: Union[str, PhoneSet]) -> str:
    """The phone of ``target`` for ``label`` of ``source`` (canonical names; unknown labels raise
    :class:`~torchlip.units.UnknownPhoneError`)."""
    src, tgt = get_phone_set(source), get_phone_set(target)
    return _map(src.name, tgt.name, src.normalize(label))
